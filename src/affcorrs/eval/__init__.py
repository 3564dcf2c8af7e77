"""Evaluation on the UMD_i one-shot affordance benchmark: pairs, metrics, harness."""

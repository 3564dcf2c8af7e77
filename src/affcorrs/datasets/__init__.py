"""Benchmark datasets read from disk: :mod:`affcorrs.datasets.umdi` (the UMD_i one-shot
affordance benchmark: samples, ground truth, the intra- and inter-class protocols)."""

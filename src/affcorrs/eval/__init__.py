"""Evaluation on the UMD_i one-shot affordance benchmark: :mod:`~affcorrs.eval.harness` plans a
run of the paper's protocol over :mod:`~affcorrs.eval.runner` (pairs) and
:mod:`~affcorrs.eval.methods` (AffCorrs and the baselines), scored by
:mod:`~affcorrs.eval.metrics` and reported by :mod:`~affcorrs.eval.report`;
:mod:`~affcorrs.eval.memory` runs the memory protocol (retrieval and fusion of supports)."""

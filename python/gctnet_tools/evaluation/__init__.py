"""Evaluation: the PyTorch reference on held-out data (``evaluate``), the metric code
shared with the Rust evaluator (``metrics``), OpenCV's baselines (``opencv_baselines``)
and the robust stage against OpenCV (``compare_robust``)."""

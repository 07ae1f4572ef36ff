"""Evaluation: the PyTorch reference on held-out data (``evaluate``), the metric code
shared with the Rust evaluator (``metrics``), the robust-estimator baselines on the data
of ``gct-infer eval`` (``baselines``, their shared loop and table; ``opencv_baselines``;
``poselib_baselines``, PoseLib and pycolmap, with PROSAC on the network's order from
``network_order``) and the robust stage against OpenCV (``compare_robust``)."""

"""The benchmark's Python side: the driver (``run``, behind ``bench/run.py``), the
PyTorch and OpenVINO timing commands, the OpenVINO export and the agreement check."""

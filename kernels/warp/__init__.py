"""Warp kernels (CPU and CUDA). Started by ibmgpu.backends; shared device functions in _common.py."""

"""Taichi kernels (CPU and CUDA). ti.init lives in ibmgpu.backends; shared ti.func math in _common.py."""

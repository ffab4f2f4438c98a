"""Device code: one module per operation family, the same module and function names in every backend.

``numpy/`` is the float64 reference; ``warp/`` and ``taichi/`` are the data-parallel kernels (CPU and CUDA).
Imported as ``ibmgpu.kernels``; resolve implementations through :mod:`ibmgpu.backends`, never directly.
"""

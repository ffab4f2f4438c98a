"""Device code: one module per operation family, the same module and function names in every backend.

``numpy/`` is the float64 reference; ``warp/`` and ``taichi/`` are the data-parallel kernels (CPU and CUDA);
``contract.py`` states what all three and the host share: the operations' signatures, enums and constants.
Imported as ``ibmgpu.kernels``; resolve implementations through :mod:`ibmgpu.backends`, never directly.
"""

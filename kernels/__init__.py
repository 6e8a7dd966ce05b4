"""Warp kernels of warp-organs (installed as ``warp_organs.kernels``).

Only ``@wp.kernel`` / ``@wp.func`` definitions live here, one module per concern; orchestration is
in the ``warp_organs`` package.
"""

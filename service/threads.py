"""Explicit thread counts for torch and the BLAS libraries behind NumPy.

Left alone, each would start one thread per core for every call, and the stepping threads,
the training worker and the event loop would fight over two cores. BLAS reads its variables
when NumPy is first imported, so `serve` calls `limit_blas_threads` before importing anything
heavy; torch can be told at any time.
"""
import os

BLAS_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS")


def limit_blas_threads(n):
    """Set the BLAS thread variables unless the operator already did."""
    for name in BLAS_VARIABLES:
        os.environ.setdefault(name, str(n))


def set_torch_threads(n):
    """torch's intra-op threads; inter-op threads too if torch has not run anything parallel yet."""
    import torch

    torch.set_num_threads(n)
    try:
        torch.set_num_interop_threads(n)
    except RuntimeError:
        pass  # already fixed for this process (set once, before any parallel work)
    return torch.get_num_threads()

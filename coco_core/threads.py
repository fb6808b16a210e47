"""One thread for inference, whatever the environment says.

On this project's 2-core machines a second BLAS or torch thread per forward pass now and then
stalls a call for far longer than the call itself takes (the pool oversubscribes the cores).
The online solver and the controller call :func:`limit_threads` when they are built, so their
timing does not depend on ``OMP_NUM_THREADS``. It sets the process-wide pools (torch's intra-op
threads and every BLAS library numpy or scipy loaded, through threadpoolctl) to one thread, once.
"""

from __future__ import annotations

_LIMIT = None


def limit_threads() -> None:
    """torch and BLAS to one thread, for the rest of the process (idempotent)."""
    global _LIMIT
    import torch

    if torch.get_num_threads() != 1:
        torch.set_num_threads(1)
    if _LIMIT is None:
        from threadpoolctl import threadpool_limits

        _LIMIT = threadpool_limits(limits=1, user_api="blas")

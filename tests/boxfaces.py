"""The faces of the box ``[-1, 1]^q``, where the exact optima of quadratics over it lie (used by
tests/test_boxqp.py and tests/test_sumsq.py for their reference optima)."""
import itertools

import torch


def faces(B: int, q: int, max_free: int | None = None):
    """Every face of ``[-1, 1]^q`` with at most ``max_free`` free coordinates: ``(free, fixed, t)``
    with ``t`` of shape ``(B, q)`` at the face's -1 or 1 on the fixed coordinates and 0 on the
    free ones."""
    top = q if max_free is None else min(q, max_free)
    for free in itertools.chain.from_iterable(itertools.combinations(range(q), r) for r in range(top + 1)):
        fixed = [j for j in range(q) if j not in free]
        for signs in itertools.product([-1.0, 1.0], repeat=len(fixed)):
            t = torch.zeros(B, q, dtype=torch.float64)
            for j, s in zip(fixed, signs):
                t[:, j] = s
            yield list(free), fixed, t

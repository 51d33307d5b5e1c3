"""The compiled BFS kernel, imported only where numba is wanted (world, batch, planners)."""
import numba as nb
import numpy as np


@nb.njit(cache=True, nogil=True)
def bfs_field_jit(neighbors: np.ndarray, goal: int, out: np.ndarray) -> None:
    out[:] = 2**30
    if neighbors[goal, 0] < 0:
        return
    queue = np.empty(out.shape[0], dtype=np.int64)
    head, tail = 0, 1
    queue[0] = goal
    out[goal] = 0
    while head < tail:
        c = queue[head]
        head += 1
        d = out[c] + 1
        for a in range(1, 5):
            n = neighbors[c, a]
            if n >= 0 and out[n] > d:
                out[n] = d
                queue[tail] = n
                tail += 1



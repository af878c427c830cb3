"""Fixed-point acceleration for implicit coupling: constant relaxation, Aitken, IQN-ILS.

The second participant owns the interface data x (the state it sends) and its new value
H(x) after a coupling iteration; each accelerator proposes the next x from the history of
one window (IQN-ILS may also keep columns from earlier windows). Residual r = H(x) - x.
Field scaling: each block of the vector (position, velocity, ...) is divided by its norm at
the first iteration of the window, so metres and metres per second weigh alike (as preCICE's
residual-sum preconditioner does).
"""
from __future__ import annotations

import numpy as np


class Accelerator:
    def __init__(self, relaxation: float):
        if not 0 < relaxation <= 1:
            raise ValueError(f"relaxation must be in (0, 1], got {relaxation}")
        self.relaxation = relaxation

    def start_window(self, scale: np.ndarray) -> None:
        """scale: per-entry weight for this window (1 / block norm)."""
        self.scale = scale

    def next(self, x: np.ndarray, hx: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def end_window(self) -> None:
        pass


class ConstantRelaxation(Accelerator):
    def next(self, x, hx):
        return x + self.relaxation * (hx - x)


class Aitken(Accelerator):
    """Aitken's dynamic under-relaxation (Irons & Tuck form); first iteration uses `relaxation`."""

    def start_window(self, scale):
        super().start_window(scale)
        self.prev_r = None
        self.omega = self.relaxation

    def next(self, x, hx):
        r = (hx - x) * self.scale
        if self.prev_r is not None:
            dr = r - self.prev_r
            denom = dr @ dr
            if denom > 0:
                self.omega = -self.omega * (self.prev_r @ dr) / denom
        self.prev_r = r
        return x + self.omega * (hx - x)


class IQNILS(Accelerator):
    """Interface quasi-Newton with inverse Jacobian from a least-squares fit (Degroote et al.).

    V holds differences of residuals, W differences of H(x); columns whose contribution is
    numerically dependent are dropped (singular values below `filter_limit` relative to the
    largest), which is the usual guard against ill-conditioning.
    """

    def __init__(self, relaxation: float, reuse_windows: int = 0, filter_limit: float = 1e-12):
        super().__init__(relaxation)
        self.reuse_windows = reuse_windows
        self.filter_limit = filter_limit
        self.old_windows: list[tuple[list, list]] = []

    def start_window(self, scale):
        super().start_window(scale)
        self.rs: list[np.ndarray] = []
        self.hxs: list[np.ndarray] = []

    def next(self, x, hx):
        # Residuals are kept unscaled so that columns reused from earlier windows are
        # weighed with this window's scaling, like the new ones.
        self.rs.append(hx - x)
        self.hxs.append(hx.copy())
        r = self.rs[-1] * self.scale
        V_cols, W_cols = [], []
        for i in range(len(self.rs) - 1, 0, -1):
            V_cols.append((self.rs[i] - self.rs[i - 1]) * self.scale)
            W_cols.append(self.hxs[i] - self.hxs[i - 1])
        for Vo, Wo in self.old_windows:
            V_cols.extend(v * self.scale for v in Vo)
            W_cols.extend(Wo)
        if not V_cols:
            return x + self.relaxation * (hx - x)
        V = np.column_stack(V_cols)
        W = np.column_stack(W_cols)
        U, s, Vt = np.linalg.svd(V, full_matrices=False)
        keep = s > self.filter_limit * s[0] if s.size and s[0] > 0 else np.zeros(0, bool)
        if not keep.any():
            return x + self.relaxation * (hx - x)
        alpha = Vt[keep].T @ ((U[:, keep].T @ (-r)) / s[keep])
        return hx + W @ alpha

    def end_window(self):
        if self.reuse_windows <= 0 or len(self.rs) < 2:
            return
        V = [self.rs[i] - self.rs[i - 1] for i in range(len(self.rs) - 1, 0, -1)]
        W = [self.hxs[i] - self.hxs[i - 1] for i in range(len(self.hxs) - 1, 0, -1)]
        self.old_windows.insert(0, (V, W))
        del self.old_windows[self.reuse_windows:]


def make_accelerator(kind: str, relaxation: float, reuse_windows: int = 0) -> Accelerator:
    if kind == "constant":
        return ConstantRelaxation(relaxation)
    if kind == "aitken":
        return Aitken(relaxation)
    if kind == "iqn-ils":
        return IQNILS(relaxation, reuse_windows)
    raise ValueError(f"unknown acceleration {kind!r}; expected constant, aitken or iqn-ils")

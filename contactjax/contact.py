"""Contact kinematics (eq. 3-6): contact models, contact Jacobians, loop closure, Table 1.

Conventions (see :mod:`contactjax.spatial`): twists are world-coordinate spatial twists
[v; w], v the velocity of the point at the world origin.  The contact velocity v_c of finger i
is the twist of the object relative to the fingertip expressed in the contact frame S_fc
(eq. 3): V_o = V_f,i + J_c,i v_c,i with J_c,i = gamma_2^{-1}(T_w^f,i T_f^fc,i).
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp

from .spatial import adjoint

__all__ = ["ContactModel", "MODELS", "get_model", "contact_jacobian", "loop_closure", "stacked_jacobian", "solvability"]

_NAMES = ("vx", "vy", "vz", "wx", "wy", "wz")


@dataclasses.dataclass(frozen=True)
class ContactModel:
    """Which components of the contact velocity v_c (in S_fc, order vx vy vz wx wy wz) are free.

    Static (hashable) -- pass it where a static choice is expected.  The paper's section 3.1:
    ``sliding`` frees (vx, vy); ``rolling`` frees (wx, wy); ``rolling-twist`` frees (wx, wy, wz).
    """

    name: str
    free: tuple[int, ...]

    @property
    def k(self) -> int:
        """Number of free components (6 - l, l the number of contact conditions)."""
        return len(self.free)

    @property
    def l(self) -> int:  # noqa: E743 - the paper's symbol
        return 6 - len(self.free)

    @property
    def tangent_symmetric(self) -> bool:
        """True if the free set is invariant under a rotation of S_fc about its normal, so the
        model depends only on the contact point and tangent plane (not on the in-plane axes)."""
        f = set(self.free)
        return ((0 in f) == (1 in f)) and ((3 in f) == (4 in f))


MODELS = {
    "sliding": ContactModel("sliding", (0, 1)),
    "rolling": ContactModel("rolling", (3, 4)),
    "rolling-twist": ContactModel("rolling-twist", (3, 4, 5)),
}


def get_model(contact) -> ContactModel:
    """A :class:`ContactModel` from a name in :data:`MODELS`, a ContactModel, or a tuple of free
    component names/indices, e.g. ``("wx", "wy", "wz", "vz")``."""
    if isinstance(contact, ContactModel):
        return contact
    if isinstance(contact, str):
        if contact not in MODELS:
            raise ValueError(
                f"contact: unknown contact model {contact!r}; choose one of {sorted(MODELS)} or a tuple of free "
                f"components"
            )
        return MODELS[contact]
    try:
        idx = tuple(sorted({_NAMES.index(c) if isinstance(c, str) else int(c) for c in contact}))
    except (TypeError, ValueError):
        raise ValueError(f"contact: cannot read free components from {contact!r}; use names from {_NAMES}") from None
    if not idx or idx[0] < 0 or idx[-1] > 5 or len(idx) == 6:
        raise ValueError(f"contact: free components must be a non-empty proper subset of {_NAMES}, got {contact!r}")
    return ContactModel("custom:" + ",".join(_NAMES[i] for i in idx), idx)


def contact_jacobian(T_wf, T_ffc):
    """J_c,i of eq. 3: (6, 6) map from v_c in S_fc to world twists, gamma_2^{-1}(T_w^f T_f^fc).

    Args:
      T_wf: (4, 4) world pose of the fingertip frame S_f.
      T_ffc: (4, 4) contact frame in S_f, e.g. ``surface.transform(u)`` (eq. 2).
    """
    return adjoint(T_wf @ T_ffc)


def loop_closure(twists):
    """Delta v_f,h of eq. 5-6: (n, 6) fingertip twists -> (n-1, 6) differences V_f,i - V_f,1.

    With eq. 3 for fingers 1 and i: V_f,i - V_f,1 = J_c,1 v_c,1 - J_c,i v_c,i.
    """
    return twists[1:] - twists[:1]


def stacked_jacobian(cols):
    """J~_c,h of eq. 6 / fig. 3 from per-finger free columns ``cols`` (n, 6, k): the
    (6(n-1), n k) block matrix with J~_c,1 in every block row and -J~_c,i in block (i-1, i)."""
    n, _, k = cols.shape
    rows = []
    for i in range(1, n):
        blocks = [cols[0]] + [(-cols[i] if j == i else jnp.zeros_like(cols[0])) for j in range(1, n)]
        rows.append(jnp.concatenate(blocks, -1))
    return jnp.concatenate(rows, 0)


def solvability(n_fingers: int, model, refined: bool = False) -> int:
    """The case of Table 1 for n fingers and a contact model (l contact conditions each):
    1 if l n >= 6 + 2n (determined from one sample), 2 if 6 < l n < 6 + 2n (several samples
    needed), 3 if l n <= 6 (underdetermined for any number of samples).

    ``refined=True`` corrects the paper's count: when no angular component is free (sliding),
    the 3(n-1) angular rows of eq. 6 read 0 = 0 for every u and carry no information, so the
    informative equations per sample are 3(n-1), not 6(n-1).  Sliding with n = 3 is then
    underdetermined (case 3), although Table 1 puts it in case 1.
    """
    model = get_model(model)
    n = int(n_fingers)
    rows = 6 * (n - 1)
    if not any(j >= 3 for j in model.free):
        rows -= 3 * (n - 1)
    per_sample = rows - model.k * n if refined else model.l * n - 6
    if per_sample >= 2 * n:
        return 1
    if per_sample > 0:
        return 2
    return 3

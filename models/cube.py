"""The cube (hexahedron) and its nine face errors (conventions, paper eq. 1).

Faces are numbered 1..6.  Nominal outward normals in b: face 1 -z, 2 -y,
3 +x, 4 +y, 5 -x, 6 +z.
"""
from __future__ import annotations

import numpy as np

from .rotations import I3, skew

OPPOSITE = {1: 6, 6: 1, 2: 4, 4: 2, 3: 5, 5: 3}
NOMINAL_NORMALS = np.array(
    [[0, 0, -1], [0, -1, 0], [1, 0, 0], [0, 1, 0], [-1, 0, 0], [0, 0, 1]], dtype=float
)

# d(face vector)/d(face error): for each face, a list of (error index within
# the nine, component, coefficient), straight from the conventions' table.
# Order of the nine: dth_x2 dth_z3 dth_y3 dth_z4 dth_x4 dth_z5 dth_y5 dth_y6 dth_x6
_FACE_TERMS = {
    1: (),
    2: ((0, 2, 1.0),),
    3: ((1, 1, -1.0), (2, 2, 1.0)),
    4: ((3, 0, 1.0), (4, 2, -1.0)),
    5: ((5, 1, 1.0), (6, 2, -1.0)),
    6: ((7, 0, -1.0), (8, 1, 1.0)),
}


def face_vector(face_errors: np.ndarray, face: int) -> np.ndarray:
    """Un-normalised outward normal of ``face`` in b (face_errors: 9 angles, rad)."""
    v = NOMINAL_NORMALS[face - 1].copy()
    for k, comp, coef in _FACE_TERMS[face]:
        v[comp] += coef * face_errors[k]
    return v


def face_vector_jacobian(face: int) -> np.ndarray:
    """d face_vector / d face_errors, shape (3, 9) (constant: the model is linear)."""
    J = np.zeros((3, 9))
    for k, comp, coef in _FACE_TERMS[face]:
        J[comp, k] = coef
    return J


def face_normals(face_errors: np.ndarray) -> np.ndarray:
    """All six outward unit normals in b, shape (6, 3)."""
    V = np.array([face_vector(face_errors, f) for f in range(1, 7)])
    return V / np.linalg.norm(V, axis=1, keepdims=True)


def _unit_and_jacobian(v: np.ndarray):
    n = np.linalg.norm(v)
    u = v / n
    return u, (I3 - np.outer(u, u)) / n


def contact_C_b_s(face_errors: np.ndarray, face_on_slab: int, face_on_block: int, with_jacobian: bool = False):
    """C_b^s of a position (conventions "Contact", paper eq. 8); ``face_errors``: the nine (rad).

    z_s = -n_A, y_s = -normalize(n_B - (n_B . z_s) z_s), x_s = y_s x z_s; the
    rows of C_b^s are x_s, y_s, z_s in b.  With ``with_jacobian`` also returns
    dC (9, 3, 3): the derivative of C_b^s with respect to the nine face errors.
    """
    e = face_errors
    a = face_vector(e, face_on_slab)
    b = face_vector(e, face_on_block)
    ua, Ja = _unit_and_jacobian(a)
    z = -ua
    bz = b @ z
    p = b - bz * z
    up, Jp = _unit_and_jacobian(p)
    y = -up
    x = np.array([y[1] * z[2] - y[2] * z[1], y[2] * z[0] - y[0] * z[2], y[0] * z[1] - y[1] * z[0]])
    C = np.vstack([x, y, z])
    if not with_jacobian:
        return C
    da = face_vector_jacobian(face_on_slab)  # (3, 9)
    db = face_vector_jacobian(face_on_block)
    dz = -Ja @ da
    dp = db - np.outer(z, z @ db + b @ dz) - bz * dz
    dy = -Jp @ dp
    dx = skew(y) @ dz - skew(z) @ dy  # d(y x z)
    dC = np.stack([dx.T, dy.T, dz.T], axis=1)  # (9, 3 rows, 3)
    return C, dC


def face_on_slab_from_gravity(f_b: np.ndarray) -> int:
    """The face lying on the slab given the specific force in b at rest (up)."""
    return int(np.argmax(-(NOMINAL_NORMALS @ f_b))) + 1

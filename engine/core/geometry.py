"""Rigid-transform helpers shared by all stages.

Convention (the one written convention of the project)::

    p_target = target_from_source @ p_source        (relative transforms, edges)
    p_world  = world_from_scan @ p_scan             (absolute poses, nodes)

so the relative transform of an edge is ``target_from_source = inv(world_from_target) @ world_from_source``.
Transforms are ``(4, 4)`` float64 numpy arrays; points are ``(N, 3)`` float64 arrays.
"""

from __future__ import annotations

import math

import numpy as np

from engine.core.errors import InvalidTransformError

_ORTHO_TOL = 1e-4

#: the largest translation a transform may have, in scan units. float64 holds about 16 significant digits,
#: so at 1e15 its spacing is 0.125: a pose that far out cannot place a point to within a unit (in any of
#: the supported units, mm included) and is no registration result. The largest real coordinates are far
#: below it (Earth-centred coordinates in millimetres: about 6.4e9), and sums of squares of such values
#: (norms, means of squared residuals over millions of points: about 1e36) stay far from float64's 1.8e308
#: limit, where a 1e300 translation overflows at the first norm.
MAX_TRANSLATION = 1e15


def validate_transform(T: object, name: str = "transform", *, tol: float = _ORTHO_TOL) -> np.ndarray:
    """Check that ``T`` is a finite 4x4 rigid transform and return it as float64.

    Rotations orthonormal to within ``tol`` (as stored by most tools: 3DMatch files are orthonormal to
    about 1e-5) are accepted and re-orthonormalised exactly. Translations must be below
    :data:`MAX_TRANSLATION` (1e15 scan units) in every coordinate.

    Raises
    ------
    InvalidTransformError
        naming ``name`` and what is wrong.
    """
    try:
        A = np.asarray(T, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InvalidTransformError(name, f"not numeric ({exc})") from None
    except OverflowError:  # a Python integer beyond float64 (10**400)
        raise InvalidTransformError(name, "a number is too large for a transform") from None
    except RecursionError:
        raise InvalidTransformError(name, "not a 4x4 matrix (nested too deeply)") from None
    if A.shape != (4, 4):
        raise InvalidTransformError(name, f"shape {A.shape}, expected (4, 4)")
    if not np.all(np.isfinite(A)):
        raise InvalidTransformError(name, "contains NaN or inf")
    big = float(np.abs(A[:3, 3]).max())
    if big >= MAX_TRANSLATION:
        raise InvalidTransformError(
            name, f"translation component {big:.3g} is not below {MAX_TRANSLATION:.0e} scan units (float64 cannot "
            "place a point to within a unit that far out)")
    if not np.allclose(A[3], [0.0, 0.0, 0.0, 1.0], atol=1e-9):
        raise InvalidTransformError(name, f"last row is {A[3].tolist()}, expected [0, 0, 0, 1]")
    R = A[:3, :3]
    err = float(np.abs(R.T @ R - np.eye(3)).max())
    if err > tol:
        raise InvalidTransformError(name, f"rotation is not orthonormal (max |R^T R - I| = {err:.2e})")
    det = float(np.linalg.det(R))
    if det <= 0:
        raise InvalidTransformError(name, f"rotation has determinant {det:.3f} (a reflection)")
    out = A.copy()
    out[:3, :3] = project_to_so3(R)
    return out


#: a cloud whose centre lies this many of its radii from its frame's origin counts as far from it
#: (georeferenced coordinates: kilometres away, metres across)
FAR_FROM_ORIGIN = 10.0


def far_anchor(centre: np.ndarray, radius: float) -> np.ndarray:
    """``centre`` when a cloud of that centre and radius lies far from its frame's origin (more than
    ``FAR_FROM_ORIGIN`` radii), else the origin (zeros). ICP and the translation stages work about this point:
    about an origin kilometres away, rotation errors are multiplied by kilometres."""
    c = np.asarray(centre, dtype=np.float64)
    return c.copy() if float(np.linalg.norm(c)) > FAR_FROM_ORIGIN * max(float(radius), 1e-300) else np.zeros(3)


def weighted_centroids(A: np.ndarray, B: np.ndarray, w: np.ndarray | None = None
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Normalised weights and the weighted centroids of two corresponding point sets, batched over leading
    axes (``(..., k, 3)``; ``w`` ``(..., k)``, uniform when None): what every least-squares rigid fit
    starts from. Returns ``(w, centroid_A, centroid_B)``."""
    if w is None:
        w = np.ones(A.shape[:-1])
    w = w / np.maximum(w.sum(axis=-1, keepdims=True), 1e-300)
    return w, (w[..., None] * A).sum(axis=-2), (w[..., None] * B).sum(axis=-2)


def make_transform(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Assemble a 4x4 transform from a rotation ``(3, 3)`` and a translation ``(3,)``."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return T


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform (exact, no general matrix inverse)."""
    R = T[:3, :3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ T[:3, 3]
    return out


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4x4 transform to ``(N, 3)`` points.

    Written as ``einsum`` rather than ``points @ R.T``: numpy's matmul with a 3-wide inner dimension is
    several times slower for large ``N``.
    """
    return np.einsum("ij,nj->ni", T[:3, :3], points) + T[:3, 3]


def project_to_so3(M: np.ndarray) -> np.ndarray:
    """Closest rotation matrix to ``M`` in the Frobenius norm (SVD projection)."""
    U, _, Vt = np.linalg.svd(M)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def hat(w: np.ndarray) -> np.ndarray:
    """Skew-symmetric matrix of a 3-vector (batched over leading axes)."""
    w = np.asarray(w, dtype=np.float64)
    z = np.zeros(w.shape[:-1])
    return np.stack(
        [
            np.stack([z, -w[..., 2], w[..., 1]], -1),
            np.stack([w[..., 2], z, -w[..., 0]], -1),
            np.stack([-w[..., 1], w[..., 0], z], -1),
        ],
        -2,
    )


def so3_exp(w: np.ndarray) -> np.ndarray:
    """Rotation matrices from axis-angle vectors ``(..., 3)`` (Rodrigues)."""
    w = np.asarray(w, dtype=np.float64)
    theta = np.linalg.norm(w, axis=-1)[..., None, None]
    K = hat(w)
    small = theta < 1e-8
    safe = np.where(small, 1.0, theta)
    A = np.where(small, 1.0 - theta**2 / 6.0, np.sin(safe) / safe)
    B = np.where(small, 0.5 - theta**2 / 24.0, (1.0 - np.cos(safe)) / safe**2)
    eye = np.broadcast_to(np.eye(3), K.shape)
    return eye + A * K + B * (K @ K)


def so3_log(R: np.ndarray) -> np.ndarray:
    """Axis-angle vectors ``(..., 3)`` of rotation matrices ``(..., 3, 3)``; robust near 0 and pi."""
    R = np.asarray(R, dtype=np.float64)
    # Quaternion route is numerically stable over the whole range.
    q = rotation_to_quaternion(R)  # (..., 4) as (x, y, z, w), w >= 0
    v = q[..., :3]
    s = np.linalg.norm(v, axis=-1)
    w = np.clip(q[..., 3], -1.0, 1.0)
    angle = 2.0 * np.arctan2(s, w)
    small = s < 1e-12
    scale = np.where(small, 2.0, angle / np.where(small, 1.0, s))
    return v * scale[..., None]


def rotation_angle(R: np.ndarray) -> np.ndarray:
    """Rotation angle in radians of rotation matrices ``(..., 3, 3)``.

    ``atan2(|R - R^T| / 2, (trace - 1) / 2)``: accurate near 0 (unlike ``arccos`` of the trace) and at pi.
    """
    R = np.asarray(R, dtype=np.float64)
    s = 0.5 * np.sqrt(
        (R[..., 2, 1] - R[..., 1, 2]) ** 2 + (R[..., 0, 2] - R[..., 2, 0]) ** 2 + (R[..., 1, 0] - R[..., 0, 1]) ** 2
    )
    c = 0.5 * (R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2] - 1.0)
    return np.arctan2(s, c)


def rotation_to_quaternion(R: np.ndarray) -> np.ndarray:
    """Unit quaternions ``(x, y, z, w)`` with ``w >= 0`` from rotation matrices (batched)."""
    R = np.asarray(R, dtype=np.float64)
    shp = R.shape[:-2]
    m = R.reshape(-1, 3, 3)
    tr = m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2]
    q = np.empty((m.shape[0], 4))
    # Pick the numerically best of the four formulas per matrix.
    cand = np.stack([tr, m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]], axis=1)
    k = np.argmax(cand, axis=1)
    for case in range(4):
        idx = np.nonzero(k == case)[0]
        if idx.size == 0:
            continue
        a = m[idx]
        if case == 0:
            s = np.sqrt(np.maximum(tr[idx] + 1.0, 0.0)) * 2
            q[idx, 3] = 0.25 * s
            q[idx, 0] = (a[:, 2, 1] - a[:, 1, 2]) / s
            q[idx, 1] = (a[:, 0, 2] - a[:, 2, 0]) / s
            q[idx, 2] = (a[:, 1, 0] - a[:, 0, 1]) / s
        elif case == 1:
            s = np.sqrt(np.maximum(1.0 + a[:, 0, 0] - a[:, 1, 1] - a[:, 2, 2], 0.0)) * 2
            q[idx, 3] = (a[:, 2, 1] - a[:, 1, 2]) / s
            q[idx, 0] = 0.25 * s
            q[idx, 1] = (a[:, 0, 1] + a[:, 1, 0]) / s
            q[idx, 2] = (a[:, 0, 2] + a[:, 2, 0]) / s
        elif case == 2:
            s = np.sqrt(np.maximum(1.0 + a[:, 1, 1] - a[:, 0, 0] - a[:, 2, 2], 0.0)) * 2
            q[idx, 3] = (a[:, 0, 2] - a[:, 2, 0]) / s
            q[idx, 0] = (a[:, 0, 1] + a[:, 1, 0]) / s
            q[idx, 1] = 0.25 * s
            q[idx, 2] = (a[:, 1, 2] + a[:, 2, 1]) / s
        else:
            s = np.sqrt(np.maximum(1.0 + a[:, 2, 2] - a[:, 0, 0] - a[:, 1, 1], 0.0)) * 2
            q[idx, 3] = (a[:, 1, 0] - a[:, 0, 1]) / s
            q[idx, 0] = (a[:, 0, 2] + a[:, 2, 0]) / s
            q[idx, 1] = (a[:, 1, 2] + a[:, 2, 1]) / s
            q[idx, 2] = 0.25 * s
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 3] < 0] *= -1.0
    return q.reshape(*shp, 4)


def quaternion_to_rotation(q: np.ndarray) -> np.ndarray:
    """Rotation matrices from quaternions ``(..., 4)`` in ``(x, y, z, w)`` order (Hamilton, active)."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def relative_pose(world_from_target: np.ndarray, world_from_source: np.ndarray) -> np.ndarray:
    """``target_from_source`` implied by two absolute poses."""
    return invert(world_from_target) @ world_from_source


def pose_errors(T_est: np.ndarray, T_ref: np.ndarray) -> tuple[float, float]:
    """Rotation error (degrees) and translation error (same units as T) between two transforms."""
    dR = T_ref[:3, :3].T @ T_est[:3, :3]
    s = 0.5 * math.sqrt(
        (dR[2, 1] - dR[1, 2]) ** 2 + (dR[0, 2] - dR[2, 0]) ** 2 + (dR[1, 0] - dR[0, 1]) ** 2
    )
    c = 0.5 * (dR[0, 0] + dR[1, 1] + dR[2, 2] - 1.0)
    d = T_est[:3, 3] - T_ref[:3, 3]
    return math.degrees(math.atan2(s, c)), math.sqrt(float(d[0] * d[0] + d[1] * d[1] + d[2] * d[2]))


def random_rotation(rng: np.random.Generator, max_angle: float | None = None) -> np.ndarray:
    """A random rotation: uniform on SO(3), or with a uniform angle in [0, max_angle] (radians)."""
    if max_angle is None:
        q = rng.normal(size=4)
        return quaternion_to_rotation(q / np.linalg.norm(q))
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    return so3_exp(axis * rng.uniform(0.0, max_angle))

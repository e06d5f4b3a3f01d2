"""SE(3) / SO(3) helpers and pinhole back-projection, numpy float64.

All poses are 4x4 homogeneous matrices; see ``recon.types`` for the frame conventions.
"""

from __future__ import annotations

import numpy as np

from recon.types import Intrinsics


def nearest_indices(src: int, dst: int) -> np.ndarray:
    """(dst,) source pixel of each destination pixel under the pixel-centre convention of ``Intrinsics.scaled``."""
    return np.clip(np.floor((np.arange(dst) + 0.5) * src / dst), 0, src - 1).astype(np.int64)


def sampled_intrinsics(intrinsics: Intrinsics, rows: np.ndarray, cols: np.ndarray) -> Intrinsics:
    """Intrinsics of the image made of the source pixels ``rows`` x ``cols`` (e.g. ``nearest_indices``).

    A nearest-pixel subsampling by an even factor cannot hit the new pixel centres of ``Intrinsics.scaled``: it
    lands half a source pixel off them (a quarter of a pixel at half size: 5 mm at 2.5 m and 160 pixels wide), so
    the focal length and principal point are those of the pixels actually taken (a least-squares line through
    ``rows`` and ``cols``, exact for an even spacing).
    """
    (ax, bx), (ay, by) = (_line(np.asarray(i, dtype=np.float64)) for i in (cols, rows))
    return Intrinsics(
        fx=intrinsics.fx / ax,
        fy=intrinsics.fy / ay,
        cx=(intrinsics.cx - bx) / ax,
        cy=(intrinsics.cy - by) / ay,
        width=len(cols),
        height=len(rows),
        distortion=intrinsics.distortion,
    )


def _line(values: np.ndarray) -> tuple[float, float]:
    """(slope, intercept) of the least-squares line through (k, values[k]); plain arithmetic, not LAPACK, whose
    thread pool would compete with Open3D's for the cores on every subsampled frame."""
    if len(values) < 2:
        return 1.0, float(values[0])
    k = np.arange(len(values), dtype=np.float64)
    dk = k - k.mean()
    slope = float((dk * (values - values.mean())).sum() / (dk * dk).sum())
    return slope, float(values.mean() - slope * k.mean())


def make_pose(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(4, 4) pose from rotation R (3, 3) and translation t (3,)."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(t).reshape(3)
    return T


def invert_pose(T: np.ndarray) -> np.ndarray:
    """Inverse of one (4, 4) or a stack (..., 4, 4) of rigid transforms."""
    T = np.asarray(T, dtype=np.float64)
    R = T[..., :3, :3]
    t = T[..., :3, 3:]
    out = np.zeros_like(T)
    Rt = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3:] = -Rt @ t
    out[..., 3, 3] = 1.0
    return out


def relative_pose(T_world_a: np.ndarray, T_world_b: np.ndarray) -> np.ndarray:
    """``T_a_b``: maps points from camera b into camera a, given both camera-to-world poses."""
    return invert_pose(T_world_a) @ T_world_b


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply (4, 4) transform T to (N, 3) points."""
    return points @ T[:3, :3].T + T[:3, 3]


def skew(v: np.ndarray) -> np.ndarray:
    """(3, 3) cross-product matrix of v (3,)."""
    x, y, z = v
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def so3_exp(w: np.ndarray) -> np.ndarray:
    """Rotation matrix of the axis-angle vector w (3,), radians (Rodrigues)."""
    w = np.asarray(w, dtype=np.float64)
    theta = np.linalg.norm(w)
    if theta < 1e-12:
        return np.eye(3) + skew(w)
    K = skew(w / theta)
    return np.eye(3) + np.sin(theta) * K + (1.0 - np.cos(theta)) * K @ K


def so3_log(R: np.ndarray) -> np.ndarray:
    """Axis-angle vector (3,), radians, of rotation matrix R; stable near 0 and pi."""
    q = matrix_to_quaternion(R)  # (x, y, z, w), w >= 0
    v = q[:3]
    s = np.linalg.norm(v)
    if s < 1e-12:
        return 2.0 * v
    angle = 2.0 * np.arctan2(s, q[3])
    return v / s * angle


def orthonormalize_poses(poses: np.ndarray) -> np.ndarray:
    """(..., 4, 4) poses with each rotation block replaced by the nearest rotation (SVD projection onto SO(3)).

    Pose files that store matrices as text (7-Scenes, KITTI, Open3D logs) carry rotations a few 1e-4 off
    orthonormal (7-Scenes: determinant 0.9997), and ``arccos((tr R - 1) / 2)`` of such a matrix composed with its
    own inverse reads 1-1.4 degrees instead of 0: a floor under every rotation error measured against them.
    """
    out = np.array(poses, dtype=np.float64, copy=True)
    flat = out.reshape(-1, 4, 4)
    R = flat[:, :3, :3]
    off = np.abs(R @ R.transpose(0, 2, 1) - np.eye(3)).max(axis=(1, 2)) > 1e-10  # the others stay bit for bit
    U, _, Vt = np.linalg.svd(R[off])
    U[np.linalg.det(U @ Vt) < 0, :, -1] *= -1  # a reflection is not a rotation
    flat[off, :3, :3] = U @ Vt
    return out


def rotation_angle_deg(R: np.ndarray) -> np.ndarray | float:
    """Rotation angle in degrees, ``arccos((tr R - 1) / 2)``, of one (3, 3) or a stack (..., 3, 3)."""
    tr = np.trace(np.asarray(R), axis1=-2, axis2=-1)
    return np.degrees(np.arccos(np.clip((tr - 1.0) / 2.0, -1.0, 1.0)))


def quaternion_to_matrix(q: np.ndarray) -> np.ndarray:
    """(3, 3) rotation from a quaternion (x, y, z, w) (TUM order); normalised first."""
    x, y, z, w = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def matrix_to_quaternion(R: np.ndarray) -> np.ndarray:
    """Quaternion (x, y, z, w) with w >= 0 of a (3, 3) rotation (Shepperd's method)."""
    R = np.asarray(R, dtype=np.float64)
    tr = np.trace(R)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = [(R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s, 0.25 * s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = [0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s, (R[2, 1] - R[1, 2]) / s]
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = [(R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s, (R[0, 2] - R[2, 0]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = [(R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s, (R[1, 0] - R[0, 1]) / s]
    q = np.array(q)
    q /= np.linalg.norm(q)
    return -q if q[3] < 0 else q


def interpolate_poses(times: np.ndarray, poses: np.ndarray, query: np.ndarray) -> np.ndarray:
    """Poses at ``query`` times (M,), linear in translation and slerp in rotation.

    times: (N,) increasing seconds; poses: (N, 4, 4). Queries outside [times[0], times[-1]] are
    clamped to the end poses; callers decide how far outside is acceptable.
    """
    query = np.asarray(query, dtype=np.float64)
    hi = np.clip(np.searchsorted(times, query), 1, len(times) - 1)
    lo = hi - 1
    span = times[hi] - times[lo]
    alpha = np.clip(np.where(span > 0, (query - times[lo]) / np.where(span > 0, span, 1), 0.0), 0, 1)
    out = np.empty((len(query), 4, 4))
    for k, (a, b, s) in enumerate(zip(lo, hi, alpha, strict=True)):
        Ra, Rb = poses[a, :3, :3], poses[b, :3, :3]
        R = Ra @ so3_exp(s * so3_log(Ra.T @ Rb))
        t = (1 - s) * poses[a, :3, 3] + s * poses[b, :3, 3]
        out[k] = make_pose(R, t)
    return out


def pixel_grid(width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """(H, W) float64 pixel-centre coordinates u (column) and v (row)."""
    return np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))


def backproject(depth: np.ndarray, intrinsics: Intrinsics, stride: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Back-project valid depth pixels into camera coordinates.

    depth: (H, W) metres, 0 invalid. Returns points (N, 3) in the camera frame, metres, and the
    flat pixel indices (N,) into the (H, W) image they came from (row-major), every ``stride`` pixels.
    """
    h, w = depth.shape
    v, u = np.mgrid[0:h:stride, 0:w:stride]  # only the sampled pixels: the check samples every 8th on a hot path
    z = depth[v, u].astype(np.float64)
    valid = z > 0
    u, v, z = u[valid], v[valid], z[valid]
    x = (u - intrinsics.cx) * z / intrinsics.fx
    y = (v - intrinsics.cy) * z / intrinsics.fy
    return np.stack([x, y, z], axis=1), (v * w + u).astype(np.int64)


def project(points: np.ndarray, intrinsics: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Project (N, 3) camera-frame points to pixels: returns uv (N, 2) and depth z (N,)."""
    z = points[:, 2]
    safe = np.where(np.abs(z) > 1e-12, z, 1e-12)
    u = intrinsics.fx * points[:, 0] / safe + intrinsics.cx
    v = intrinsics.fy * points[:, 1] / safe + intrinsics.cy
    return np.stack([u, v], axis=1), z


def nearest_pixels(points: np.ndarray, intrinsics: Intrinsics, height: int, width: int) -> tuple[np.ndarray, ...]:
    """Where camera-frame points (N, 3) land in a ``height`` x ``width`` image: (rows (M,), cols (M,) int64 of
    their nearest pixels, keep (N,) bool: in front of the camera and inside the image; M = keep.sum())."""
    uv, z = project(points, intrinsics)
    col, row = np.rint(uv[:, 0]), np.rint(uv[:, 1])
    keep = (z > 1e-6) & (col >= 0) & (col < width) & (row >= 0) & (row < height)
    return row[keep].astype(np.int64), col[keep].astype(np.int64), keep


def scale_motion(T: np.ndarray, s: float) -> np.ndarray:
    """``T`` (4, 4) scaled to ``s`` times its motion: rotation angle and translation times ``s``."""
    return make_pose(so3_exp(s * so3_log(T[:3, :3])), s * T[:3, 3])

"""Pinhole cameras in the OpenCV / Middlebury convention.

``x_cam = R @ X + t``, ``pixel ~ K @ x_cam``, ``P = K [R | t]``; the camera looks along +z of its frame, image y
points down, and pixel centres sit at integer coordinates (the top-left pixel centre is (0, 0)).

Cheirality: a camera known only as a 3x4 matrix from a projective reconstruction may see a *mirror image* of the
world (Hartley & Zisserman 6.2.3: no K with positive focal lengths and proper R puts the scene in front). Such a
camera keeps a proper K, R, t and ``cheirality = -1``: its :attr:`Camera.P` is ``-K [R | t]``, whose third row is
positive for the points it sees, so every kernel's "in front" test (third row > 0) holds for both kinds.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from .errors import InputError

_ROTATION_TOL = (
    1e-4  # |R^T R - I|, |det R - 1| allowed: Middlebury files print R to ~1e-6 orthonormality; kept as given
)
# K is homogeneous (any positive multiple is the same camera) and is normalised to K[2, 2] = 1; a K[2, 2] below this
# share of K's largest entry would turn rounding noise into focal lengths (K[2, 2] = 1e-30 gives f ~ 1e33): refused.
_MIN_K22_SHARE = 1e-9
_MAX_ASPECT = 100.0  # fy / fx (and fx / fy) beyond this is a mistyped K, not a lens: real pixels are within ~2


def _as_matrix(name: str, value, shape: tuple[int, ...]) -> np.ndarray:
    wanted = f"{name} must be a {'x'.join(map(str, shape))} array of real numbers"
    try:
        if isinstance(value, str | bytes) or np.asarray(value).dtype.kind in "USVMmc":  # "1.5" would read as 1.5
            raise InputError(f"{wanted}, got {value!r}")
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError, OverflowError) as error:  # ragged, an object, an int beyond float64
        if isinstance(error, InputError):
            raise
        raise InputError(f"{wanted} ({error})") from None
    if array.shape != shape:
        raise InputError(f"{name} must have shape {shape}, got {array.shape}")
    if not np.all(np.isfinite(array)):
        raise InputError(f"{name} contains NaN or infinity: {array.tolist()}")
    return array


def _whole(value) -> int | None:
    """``value`` as an int when it is one finite whole real number (``640``, ``np.int32(640)``, ``640.0``), else
    None (bools, strings, NaN, infinity, arrays of several numbers)."""
    if isinstance(value, bool | np.bool_ | str | bytes):
        return None
    array = np.asarray(value) if not isinstance(value, list | tuple | dict | set) else None
    if array is None or array.shape != () or array.dtype.kind not in "iuf":
        return None
    number = array.item()
    if not np.isfinite(number) or number != int(number):
        return None
    return int(number)


def _pixel_count(name: str, value) -> int:
    """An image width or height: a positive whole number of pixels, or an InputError naming it."""
    number = _whole(value)
    if number is None or number <= 0:
        raise InputError(f"{name} must be a positive integer (pixels) or None, got {value!r}")
    return number


def _normalised_intrinsics(K: np.ndarray) -> np.ndarray:
    """K divided by K[2, 2], after checking it is a pinhole intrinsic matrix: upper triangular, last row (0, 0, c)
    with c > 0 and not negligible next to K's other entries, finite positive focal lengths of a sane aspect."""
    scale = float(np.abs(K).max())
    if np.any(np.abs(np.tril(K, -1)) > 1e-12 * max(1.0, scale)):
        raise InputError(f"K must be upper triangular with last row (0, 0, 1) (OpenCV convention), got {K.tolist()}")
    if not K[2, 2] > 0:
        raise InputError(f"K[2, 2] must be positive (normally 1), got {float(K[2, 2])!r}: K = {K.tolist()}")
    with np.errstate(over="ignore"):  # an overflow shows as inf: refused below
        normalised = K / K[2, 2]
    if K[2, 2] < _MIN_K22_SHARE * scale:
        raise InputError(
            f"K[2, 2] = {float(K[2, 2])!r} is negligible next to K's largest entry {scale!r} (the focal length "
            f"would be {normalised[0, 0]:.3g} pixels): K's last row must be (0, 0, 1); check the file's layout"
        )
    K = normalised
    fx, fy = float(K[0, 0]), float(K[1, 1])
    if not (np.isfinite(fx) and np.isfinite(fy) and fx > 0 and fy > 0):
        raise InputError(f"K must have positive focal lengths, got fx = {fx!r}, fy = {fy!r}: K = {K.tolist()}")
    if abs(np.log(fy) - np.log(fx)) > np.log(_MAX_ASPECT):
        raise InputError(
            f"K's focal lengths fx = {fx!r}, fy = {fy!r} differ by more than {_MAX_ASPECT:g} times; real pixels are "
            "nearly square: check K"
        )
    return K


def rq_decompose(M: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Split a 3x3 matrix as ``M = scale * K @ R`` with K upper triangular, positive diagonal, ``K[2, 2] = 1``.

    Args:
        M: (3, 3) float64, the left block of a projection matrix; any non-zero scale and sign.

    Returns:
        K (3, 3) with positive focal lengths and ``K[2, 2] = 1``; R (3, 3) a rotation (det +1); the scale
        (negative when M has a negative determinant: P is defined up to scale, and the sign that makes R proper
        is the one that puts the scene in front of the camera for a camera of positive focal length).
    """
    import scipy.linalg  # 0.2 s to import: only when a matrix is decomposed

    sign = -1.0 if np.linalg.det(M) < 0 else 1.0
    K, R = scipy.linalg.rq(sign * M)
    signs = np.diag(np.sign(np.diag(K)))  # make diag(K) positive: (K S)(S R) with S = S^-1
    K, R = K @ signs, signs @ R
    return K / K[2, 2], R, sign * K[2, 2]


@dataclass(frozen=True, eq=False)
class Camera:
    """A calibrated pinhole camera.

    Attributes:
        K: (3, 3) float64 intrinsics, upper triangular, positive focal lengths, ``K[2, 2] = 1``; a K given with
            another positive ``K[2, 2]`` is divided by it (refused when it is negligible: see ``_MIN_K22_SHARE``).
        R: (3, 3) float64 world-to-camera rotation, det +1.
        t: (3,) float64 world-to-camera translation (world units).
        width, height: image size in pixels, or None when unknown (needed by :meth:`frustum_planes`).
        cheirality: +1 (a real camera: the scene is at positive camera-frame z) or -1 (a mirror-image calibration:
            the scene is at negative z; see the module docstring).
    """

    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    width: int | None = None
    height: int | None = None
    cheirality: int = 1
    _P: np.ndarray = field(init=False, repr=False)

    def __post_init__(self):
        K = _as_matrix("K", self.K, (3, 3))
        R = _as_matrix("R", self.R, (3, 3))
        t = _as_matrix("t", np.ravel(self.t) if np.ndim(self.t) == 2 else self.t, (3,))
        K = _normalised_intrinsics(K)
        with np.errstate(over="ignore", invalid="ignore"):  # a huge R overflows to inf: refused just below
            orthogonality = np.abs(R.T @ R - np.eye(3)).max()
        if not orthogonality <= _ROTATION_TOL or abs(np.linalg.det(R) - 1.0) > _ROTATION_TOL:
            raise InputError(
                f"R is not a rotation (|R^T R - I| = {orthogonality:.2e}, det R = {np.linalg.det(R):.6f}); "
                "pass an orthonormal matrix with det +1, or build the camera with Camera.from_P"
            )
        for name in ("width", "height"):
            value = getattr(self, name)
            if value is not None:
                object.__setattr__(self, name, _pixel_count(name, value))
        cheirality = _whole(self.cheirality)
        if cheirality not in (1, -1):
            raise InputError(f"cheirality must be +1 or -1, got {self.cheirality!r}")
        object.__setattr__(self, "cheirality", cheirality)
        for name, value in (("K", K), ("R", R), ("t", t)):
            value.setflags(write=False)
            object.__setattr__(self, name, value)
        with np.errstate(over="ignore", invalid="ignore"):  # refused just below
            P = self.cheirality * (K @ np.hstack([R, t[:, None]]))
        if not np.all(np.isfinite(P)):
            raise InputError(f"K [R | t] overflows float64 (t = {t.tolist()}): rescale the scene")
        P.setflags(write=False)
        object.__setattr__(self, "_P", P)

    @classmethod
    def from_P(cls, P, *, width: int | None = None, height: int | None = None) -> Camera:
        """Build a camera from a (3, 4) projection matrix known up to a *positive* scale (RQ decomposition).

        The sign of ``P`` is taken as given: points with ``P[2] @ [X, 1] > 0`` are in front. When that makes the
        camera a mirror image (det of the left 3x3 block < 0), the result has ``cheirality = -1``; its ``P`` is the
        input divided by a positive scale either way. Loaders of bare matrices orient the sign first
        (:func:`orient_projections`).

        Raises:
            ValueError: P is not finite or its left 3x3 block is singular (rank < 3).
        """
        P = _as_matrix("P", P, (3, 4))
        M = P[:, :3]
        if np.linalg.matrix_rank(M, tol=1e-12 * np.abs(M).max()) < 3:
            raise InputError(f"P must have a rank-3 left 3x3 block to be a finite camera, got {P.tolist()}")
        K, R, scale = rq_decompose(M)
        t = np.linalg.solve(scale * K, P[:, 3])  # P = scale K [R | t]
        return cls(K, R, t, width=width, height=height, cheirality=1 if scale > 0 else -1)

    @property
    def P(self) -> np.ndarray:
        """(3, 4) float64 ``cheirality * K [R | t]`` (``K [R | t]`` for a real camera): the third row gives the depth
        along the viewing direction, positive in front."""
        return self._P

    @property
    def center(self) -> np.ndarray:
        """(3,) float64 optical centre in world coordinates, ``-R^T t``."""
        return -self.R.T @ self.t

    @property
    def viewing_direction(self) -> np.ndarray:
        """(3,) float64 unit optical axis toward the scene (camera +z, or -z when ``cheirality = -1``), world frame."""
        return self.cheirality * self.R[2]

    @property
    def image_size(self) -> tuple[int, int] | None:
        """(width, height) in pixels, or None when unknown."""
        return None if self.width is None or self.height is None else (int(self.width), int(self.height))

    def with_image_size(self, width: int, height: int) -> Camera:
        """The same camera with a known image size."""
        return Camera(self.K, self.R, self.t, width=width, height=height, cheirality=self.cheirality)

    def project(self, X) -> tuple[np.ndarray, np.ndarray]:
        """Project world points.

        Args:
            X: (N, 3) float64 world points (or (3,) for one point).

        Returns:
            pixels (N, 2) float64 ``(u, v)`` with pixel centres at integers; depth (N,) float64 along the viewing
            direction (the camera-frame z times ``cheirality``; negative behind the camera, pixels there meaningless).
        """
        X = np.asarray(X, dtype=np.float64)
        single = X.ndim == 1
        X = np.atleast_2d(X)
        if X.shape[-1] != 3:
            raise InputError(f"X must have shape (N, 3), got {X.shape}")
        homogeneous = X @ self._P[:, :3].T + self._P[:, 3]
        depth = homogeneous[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            pixels = homogeneous[:, :2] / depth[:, None]
        return (pixels[0], depth[0]) if single else (pixels, depth)

    def backproject(self, pixels, depth) -> np.ndarray:
        """World points at the given pixels (N, 2) and depths (N,): the inverse of :meth:`project`. Returns (N, 3)."""
        pixels = np.atleast_2d(np.asarray(pixels, dtype=np.float64))
        depth = np.asarray(depth, dtype=np.float64).reshape(-1)
        rays = np.linalg.solve(self.K, np.hstack([pixels, np.ones((len(pixels), 1))]).T).T  # z = 1 in camera frame
        return (rays * (self.cheirality * depth)[:, None] - self.t) @ self.R

    def frustum_planes(self, near: float | None = None) -> np.ndarray:
        """Half-spaces bounding what the camera sees: the four image-border planes (and a near plane).

        The borders are the outer edges of the border pixels, ``u = -0.5`` and ``u = width - 0.5`` (likewise v).

        Returns:
            (4 or 5, 4) float64 rows ``(a, b, c, d)``; a world point X is inside when ``a X + d >= 0`` for every row.
        """
        if self.image_size is None:
            raise InputError("frustum_planes needs the image size: build the camera with width= and height=")
        width, height = self.image_size
        return image_rectangle_planes(self, -0.5, -0.5, width - 0.5, height - 0.5, near=near)

    def frustum_corners(self, near: float, far: float) -> np.ndarray:
        """(8, 3) world corners of the view frustum between depths near and far (near corners first)."""
        if self.image_size is None:
            raise InputError("frustum_corners needs the image size: build the camera with width= and height=")
        width, height = self.image_size
        corners = np.array([[-0.5, -0.5], [width - 0.5, -0.5], [width - 0.5, height - 0.5], [-0.5, height - 0.5]])
        return np.vstack([self.backproject(corners, np.full(4, d)) for d in (near, far)])

    def __repr__(self) -> str:
        fx, fy = self.K[0, 0], self.K[1, 1]
        c = self.center
        return f"Camera(f=({fx:.1f}, {fy:.1f}), centre=({c[0]:.4g}, {c[1]:.4g}, {c[2]:.4g}), size={self.image_size})"


def image_rectangle_planes(
    camera: Camera, u0: float, v0: float, u1: float, v1: float, *, near: float | None = None
) -> np.ndarray:
    """Half-spaces of the cone through the image rectangle ``[u0, u1] x [v0, v1]`` (see :meth:`Camera.frustum_planes`).

    A row ``(a, b, c, d)`` keeps X with ``a X + d >= 0``. Derivation: with ``p = P @ [X, 1]``, ``u >= u0`` and
    depth > 0 is ``p0 - u0 p2 >= 0``, and so on for the other three sides.
    """
    P = camera.P
    rows = [P[0] - u0 * P[2], u1 * P[2] - P[0], P[1] - v0 * P[2], v1 * P[2] - P[1]]
    if near is not None:
        rows.append(P[2] - np.array([0.0, 0.0, 0.0, near]))  # depth - near >= 0 (the third row of P is the depth)
    return np.array(rows)


def orient_projections(matrices: Sequence[np.ndarray], image_sizes: Sequence[tuple[int, int]]) -> list[np.ndarray]:
    """Give each bare projection matrix the sign that puts the observed scene in front (positive third row).

    A matrix from a file is known up to scale *and sign*. The scene is taken as the point nearest (least squares) to
    the rays through the image centres, which a set of cameras looking at one object nearly share; each matrix is
    negated where that point has a negative third coordinate. With fewer than two views, or rays too close to
    parallel to meet, the signs are kept as given.

    Args:
        matrices: V (3, 4) float64; image_sizes: V (width, height).
    """
    matrices = [np.asarray(P, dtype=np.float64) for P in matrices]
    if len(matrices) < 2:
        return matrices
    normal_matrix, right_side = np.zeros((3, 3)), np.zeros(3)
    for P, (width, height) in zip(matrices, image_sizes, strict=True):
        M, p4 = P[:, :3], P[:, 3]
        centre = -np.linalg.solve(M, p4)
        direction = np.linalg.solve(M, [(width - 1) / 2, (height - 1) / 2, 1.0])
        direction /= np.linalg.norm(direction)
        projector = np.eye(3) - np.outer(direction, direction)  # distance to the line = |projector (X - centre)|
        normal_matrix += projector
        right_side += projector @ centre
    if np.linalg.cond(normal_matrix) > 1e8:
        return matrices
    scene_point = np.append(np.linalg.solve(normal_matrix, right_side), 1.0)
    return [P if P[2] @ scene_point >= 0 else -P for P in matrices]


def stack_projections(cameras) -> np.ndarray:
    """(V, 3, 4) float64 projection matrices of a camera list."""
    return np.stack([camera.P for camera in cameras]) if len(cameras) else np.zeros((0, 3, 4))


def look_at(center, target, up=(0.0, 0.0, 1.0)) -> tuple[np.ndarray, np.ndarray]:
    """World-to-camera (R, t) for a camera at ``center`` looking at ``target``; image up ≈ world ``up``.

    Returns:
        R (3, 3) rotation and t (3,) so that ``x_cam = R X + t`` has +z toward the target and +y down in the image.
    """
    center, target, up = (np.asarray(a, dtype=np.float64) for a in (center, target, up))
    z = target - center
    if np.linalg.norm(z) == 0:
        raise InputError("look_at: centre and target coincide")
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:
        raise InputError("look_at: the viewing direction is parallel to up; choose another up vector")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    return R, -R @ center

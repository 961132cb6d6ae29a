"""The Franka Panda as a 7-DoF kinematic chain: one Pinocchio model, FK single and batched.

The model is loaded once from the ``example-robot-data`` wheel, the two finger joints are locked
(PROTOCOL.md: "fingers locked: 7 revolute joints") and the base is moved to (-0.6, 0, 0) in the
world, panda-gym's placement, so every position this module returns is in the world frame, metres.

Pinocchio is the reference: :meth:`PandaKinematics.ee_position` calls it directly. Pinocchio has no
batched call, so :meth:`PandaKinematics.ee_positions` runs the same chain of joint placements in
numpy over a batch (``tests/kin_panda/test_robot.py`` checks the two agree to 1e-9 m).
"""

from __future__ import annotations

import functools
import importlib.metadata
import os
import warnings
from pathlib import Path

import numpy as np
import pinocchio as pin
import torch

URDF_ENV_VAR = "KIN_PANDA_URDF"
"""Environment variable that overrides where the Panda URDF is read from."""

_URDF_IN_WHEEL = "cmeel.prefix/share/example-robot-data/robots/panda_description/urdf/panda.urdf"
LOCKED_JOINTS = ("panda_finger_joint1", "panda_finger_joint2")
EE_FRAME = "panda_hand_tcp"
BASE_POSITION_M = np.array([-0.6, 0.0, 0.0])
"""Robot base in the world frame, metres (panda-gym places the Panda here)."""
GOAL_LOW_M = np.array([-0.15, -0.15, 0.0])
"""Lower corner of the goal box, world frame, metres (panda-gym's Reach, goal_range=0.3)."""
GOAL_HIGH_M = np.array([0.15, 0.15, 0.3])
"""Upper corner of the goal box, world frame, metres."""
Q0_RAD = np.array([0.0, 0.41, 0.0, -1.85, 0.0, 2.26, 0.79])
"""panda-gym's neutral configuration, the start of every episode, radians."""
SMALL_BATCH = 24
"""Up to this many arms, ``ee_positions`` loops over Pinocchio (1 us an arm) instead of the
numpy kernel, whose fixed cost is larger than a few arms' loop."""
LINK_FRAMES = (
    "panda_link0",
    "panda_link1",
    "panda_link2",
    "panda_link3",
    "panda_link4",
    "panda_link5",
    "panda_link6",
    "panda_link7",
    "panda_link8",
    EE_FRAME,
)
"""Frames whose origins, joined in order, draw the arm (rendering)."""


def find_panda_urdf(path: str | os.PathLike[str] | None = None) -> Path:
    """Locate ``panda.urdf``: the explicit ``path``, else ``$KIN_PANDA_URDF``, else the wheel.

    ``example-robot-data`` 6.x ships no Python loader, only the files under ``cmeel.prefix/``;
    they are found through the installed distribution's metadata, not a hard-coded prefix.
    """
    candidate = path if path is not None else os.environ.get(URDF_ENV_VAR)
    if candidate is not None:
        urdf = Path(candidate)
        if not urdf.is_file():
            source = "urdf_path" if path is not None else f"${URDF_ENV_VAR}"
            raise FileNotFoundError(f"{source}={str(candidate)!r}: no such file")
        return urdf
    try:
        dist = importlib.metadata.distribution("example-robot-data")
    except importlib.metadata.PackageNotFoundError:
        raise FileNotFoundError(
            "the Panda URDF was not found: install the 'example-robot-data' package "
            f"(pip install example-robot-data), or set ${URDF_ENV_VAR} to a panda.urdf"
        ) from None
    urdf = Path(str(dist.locate_file(_URDF_IN_WHEEL)))
    if not urdf.is_file():
        raise FileNotFoundError(
            f"example-robot-data {dist.version} is installed but has no {_URDF_IN_WHEEL}; "
            "reinstall it (pip install --force-reinstall example-robot-data) "
            f"or set ${URDF_ENV_VAR}"
        )
    return urdf


class PandaKinematics:
    """Forward kinematics of the 7-DoF Panda (fingers locked, base at ``BASE_POSITION_M``).

    Every method returns fresh arrays, never live views into ``pin.Data``.
    """

    def __init__(self, urdf_path: str | os.PathLike[str] | None = None) -> None:
        self.urdf_path = find_panda_urdf(urdf_path)
        full = pin.buildModelFromUrdf(str(self.urdf_path))
        missing = [name for name in LOCKED_JOINTS if not full.existJointName(name)]
        if missing:
            raise ValueError(f"{self.urdf_path} is not the Panda: no joint named {missing}")
        locked = [full.getJointId(name) for name in LOCKED_JOINTS]
        model = pin.buildReducedModel(full, locked, pin.neutral(full))
        # Move the base: the first joint and every frame fixed to the universe shift together.
        base = pin.SE3(np.eye(3), BASE_POSITION_M)
        model.jointPlacements[1] = base * model.jointPlacements[1]
        for frame in model.frames:
            if frame.parentJoint == 0:
                frame.placement = base * frame.placement
        if model.nq != 7 or not model.existFrame(EE_FRAME):
            raise ValueError(f"{self.urdf_path}: expected 7 joints and a frame {EE_FRAME!r}")
        self.model = model
        self._data = model.createData()
        self.ee_frame_id = model.getFrameId(EE_FRAME)
        self._link_frame_ids = [model.getFrameId(name) for name in LINK_FRAMES]
        self._build_batched_chain()

    # --- limits and constants -------------------------------------------------------------
    @property
    def lower(self) -> np.ndarray:
        """(7,) lower joint limits, radians."""
        return self.model.lowerPositionLimit.copy()

    @property
    def upper(self) -> np.ndarray:
        """(7,) upper joint limits, radians."""
        return self.model.upperPositionLimit.copy()

    @property
    def q0(self) -> np.ndarray:
        """(7,) start configuration, radians."""
        return Q0_RAD.copy()

    # --- Pinocchio: the reference -----------------------------------------------------------
    def ee_position(self, q: np.ndarray) -> np.ndarray:
        """(3,) world position of ``panda_hand_tcp`` in metres for one (7,) configuration."""
        if type(q) is not np.ndarray or q.dtype != np.float64:  # the env's step passes float64
            q = np.asarray(q, dtype=np.float64)
        pin.forwardKinematics(self.model, self._data, q)
        return pin.updateFramePlacement(self.model, self._data, self.ee_frame_id).translation.copy()

    def ee_jacobian(self, q: np.ndarray) -> np.ndarray:
        """(3, 7) d ee_position / d q in metres per radian (world-aligned axes)."""
        q = np.asarray(q, dtype=np.float64)
        jac = pin.computeFrameJacobian(
            self.model, self._data, q, self.ee_frame_id, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        )
        return jac[:3].copy()

    def link_positions(self, q: np.ndarray) -> np.ndarray:
        """(len(LINK_FRAMES), 3) world positions of the link frames, base to tool, metres."""
        pin.framesForwardKinematics(self.model, self._data, np.asarray(q, dtype=np.float64))
        return np.array([self._data.oMf[i].translation for i in self._link_frame_ids])

    # --- numpy: the batched kernel ----------------------------------------------------------
    def _build_batched_chain(self) -> None:
        """Read the constant joint placements once; every joint must rotate about its own z."""
        rotations, translations = [], []
        for joint_id in range(1, self.model.njoints):
            kind = self.model.joints[joint_id].shortname()
            if kind != "JointModelRZ":
                raise ValueError(
                    f"batched FK supports revolute-z joints only; joint "
                    f"{self.model.names[joint_id]!r} is {kind}"
                )
            placement = self.model.jointPlacements[joint_id]
            rotations.append(placement.rotation.copy())
            translations.append(placement.translation.copy())
        ee = self.model.frames[self.ee_frame_id]
        if ee.parentJoint != self.model.njoints - 1:
            raise ValueError(f"{EE_FRAME!r} must hang from the last joint")
        self._chain_rows = [
            _compile_rows(rotation, translation)
            for rotation, translation in zip(rotations, translations, strict=True)
        ]
        self._ee_offset = ee.placement.translation.copy()  # (3,) in the last joint's frame

    def ee_positions(self, q: np.ndarray) -> np.ndarray:
        """(N, 3) world positions of ``panda_hand_tcp`` in metres for an (N, 7) batch.

        Evaluated from the tool back to the base, ``p = t_1 + R_1 Rz(q_1) (t_2 + R_2 Rz(q_2)
        (... (t_7 + R_7 Rz(q_7) p_ee)))``, so only a vector (three (N,) arrays) is carried, never
        a batch of rotation matrices.
        """
        q = np.asarray(q, dtype=np.float64)
        if q.ndim != 2 or q.shape[1] != 7:
            raise ValueError(f"q must have shape (N, 7), got {q.shape}")
        if q.shape[0] <= SMALL_BATCH:
            return np.array([self.ee_position(qi) for qi in q]).reshape(-1, 3)
        cos, sin = _cos_sin(q.T)  # (7, N)
        x, y, z = (np.full(q.shape[0], value) for value in self._ee_offset)
        for i in reversed(range(7)):
            x, y = cos[i] * x - sin[i] * y, sin[i] * x + cos[i] * y  # Rz(q_i) v
            x, y, z = [_affine_row(row, x, y, z) for row in self._chain_rows[i]]  # t_i + R_i v
        return np.stack([x, y, z], axis=1)


def _cos_sin(angles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """cos and sin of a float64 array, through torch when its kernels are accurate here.

    torch's SIMD kernels (Sleef, 1 ulp) run far faster than numpy's scalar float64 ones
    (docs/performance.md, History); torch.from_numpy shares the memory, so
    nothing is copied in.
    Which kernel torch dispatches to depends on the CPU and the build, so the fast path is
    checked against numpy once per process (:func:`_torch_trig_is_accurate`) and numpy is used
    wherever it is not accurate to 1e-15.
    """
    if _torch_trig_is_accurate():
        tensor = torch.from_numpy(np.ascontiguousarray(angles))
        return torch.cos(tensor).numpy(), torch.sin(tensor).numpy()
    return np.cos(angles), np.sin(angles)


@functools.cache
def _torch_trig_is_accurate(tol: float = 1e-15) -> bool:
    """Whether torch's float64 cos/sin agree with numpy's to ``tol`` over the joint range.

    The probe is long enough to take torch's vectorised path (and its tail) on every CPU.
    """
    probe = np.linspace(-3.8, 3.8, 7 * 4099).reshape(7, -1)
    tensor = torch.from_numpy(probe)
    error = max(
        np.abs(torch.cos(tensor).numpy() - np.cos(probe)).max(),
        np.abs(torch.sin(tensor).numpy() - np.sin(probe)).max(),
    )
    if error > tol:
        warnings.warn(
            f"torch's float64 cos/sin differ from numpy's by {error:.1e} on this machine; "
            "batched FK uses numpy's (slower, exact)",
            RuntimeWarning,
            stacklevel=3,
        )
    return bool(error <= tol)


def _compile_rows(
    rotation: np.ndarray, translation: np.ndarray, tol: float = 1e-12
) -> list[tuple[list[tuple[int, float]], float]]:
    """Row k of ``t + R v`` as its nonzero terms [(component, coefficient)] and offset t_k.

    The Panda's joint rotations are signed axis permutations up to round-off (cos(pi/2) is
    6e-17 in the URDF's rpy), so entries below ``tol`` are dropped: an error under 1e-12 m.
    """
    rows = []
    for k in range(3):
        terms = [(j, float(c)) for j, c in enumerate(rotation[k]) if abs(c) > tol]
        terms = [
            (j, 1.0 if abs(c - 1.0) < tol else -1.0 if abs(c + 1.0) < tol else c) for j, c in terms
        ]
        rows.append((terms, float(translation[k])))
    return rows


def _affine_row(
    row: tuple[list[tuple[int, float]], float], x: np.ndarray, y: np.ndarray, z: np.ndarray
) -> np.ndarray:
    """One component of ``t + R v`` from a row compiled by :func:`_compile_rows`."""
    terms, offset = row
    components = (x, y, z)
    out: np.ndarray | None = None
    for j, coefficient in terms:
        term = components[j] if coefficient == 1.0 else components[j] * coefficient
        out = term if out is None else out + term
    if out is None:
        return np.full_like(x, offset)
    return out + offset if offset != 0.0 else out


@functools.lru_cache(maxsize=4)
def load_panda(urdf_path: str | None = None) -> PandaKinematics:
    """The shared :class:`PandaKinematics` for ``urdf_path`` (built once per path and process).

    With ``urdf_path=None``, ``$KIN_PANDA_URDF`` and then the wheel are used.
    """
    return PandaKinematics(urdf_path)

"""The simulated slave robot: a KUKA LBR iiwa 14 R820 in PyBullet holding a pen over a contact surface.

This is the only PyBullet code in the project. The station gives it a Cartesian tool-tip target each control
tick (the output of its PID stage, §II-B end); the wrapper solves the inverse kinematics with the tool
pointing down and the 7th degree of freedom held near a rest posture in the null space (DESIGN.md §9),
clips the joint targets to the robot's position and speed limits, and drives the joints with PyBullet's
position control within the effort limits. The flange force/torque sensor (the fixed `tool_joint`) gives
F_se, the force the environment exerts on the pen.

Every instance owns two private physics clients (never PyBullet's default one): the simulated world, and a
never-stepped kinematic twin used only for IK and forward kinematics, so solving IK never disturbs the
simulated state. Both run in DIRECT mode unless `gui` is set, and the simulation is deterministic.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pybullet as pb

from common.materials import get_material
from common.numerics import clip, vector_norm

logger = logging.getLogger(__name__)

GRAVITY_M_S2 = 9.81

TOOL_DOWN_QUAT_XYZW = (0.0, 1.0, 0.0, 0.0)
"""Tool orientation target: a half turn about world y, so the tool z axis points to −world z (pen down)."""

_SURFACE_THICKNESS_M = 0.05
_POSITION_GAIN = 0.1
"""PyBullet motor position gain per physics substep (motor speed target = feed-forward + gain · error / dt).
Within a tick the joint targets are interpolated linearly with a matching feed-forward speed, so the motion is
smooth and the pen's own inertia hardly shows in the force sensor."""
_IK_ITERATIONS = 15
_IK_RESIDUAL_M = 1e-5
_IK_OUTER_ITERATIONS = 4
"""PyBullet's null-space IK settles a fraction of a millimetre off target (the rest-pose pull is not fully
projected out); re-aiming at target + residual a few times removes that bias."""
_IK_MAX_AIM_OFFSET_M = 0.005
"""Largest re-aim offset (the bias is below 1 mm where the target is reachable)."""


JOINT_SPEED_MARGIN = 0.99
"""Fraction of the joint velocity limits the joint targets may use per tick."""


@dataclass(frozen=True)
class RobotConfig:
    """Settings of the simulated slave robot and its surface."""

    control_dt_s: float = 0.01
    """One control tick (the paper's 100 Hz)."""
    substeps: int = 4
    """Physics steps per control tick."""
    ik_every_ticks: int = 1
    """Control ticks per full IK solve. Above 1 (a 1 kHz loop), the ticks in between follow the solutions'
    trend plus a first-order Jacobian step that keeps the pen's orientation: the target moves well under a
    millimetre between solves, where that step is exact to micrometres, at a fraction of a solve's cost."""
    gui: bool = False
    """Open PyBullet's GUI instead of DIRECT (only one GUI per process)."""
    surface: str = "soft_silicon"
    """Material name from common.materials; "none" places no surface."""
    surface_top_z_m: float = 0.20
    """World z of the surface's top face (the robot base stands at the origin)."""
    surface_center_m: tuple[float, float] = (0.55, 0.0)
    """World (x, y) of the surface's centre."""
    surface_size_m: tuple[float, float] = (0.5, 0.5)
    """Surface extent along world x and y."""
    rest_posture_rad: tuple[float, ...] = (0.0, 0.5730, 0.0, -1.6317, 0.0, 0.9369, 0.0)
    """Elbow-up pose in the x–z plane with the pen pointing down, its tip at about (0.55, 0, 0.25): the start
    pose and the IK null-space rest pose."""

    def __post_init__(self) -> None:
        if not self.control_dt_s > 0.0:
            raise ValueError(f"control_dt_s must be > 0, got {self.control_dt_s!r}")
        if self.substeps < 1:
            raise ValueError(f"substeps must be >= 1, got {self.substeps!r}")
        if self.ik_every_ticks < 1:
            raise ValueError(f"ik_every_ticks must be >= 1, got {self.ik_every_ticks!r}")
        if len(self.rest_posture_rad) != 7:
            raise ValueError(f"rest_posture_rad needs 7 values, got {len(self.rest_posture_rad)}")
        if len(self.surface_center_m) != 2 or len(self.surface_size_m) != 2:
            raise ValueError("surface_center_m and surface_size_m need two values each (x, y)")
        if min(self.surface_size_m) <= 0.0:
            raise ValueError(f"surface_size_m must be positive, got {self.surface_size_m!r}")
        get_material(self.surface)  # raises ValueError naming the valid materials

    @property
    def physics_dt_s(self) -> float:
        """One physics step."""
        return self.control_dt_s / self.substeps


@dataclass
class RobotState:
    """What the slave's sensors report after a tick, all in the world frame (robot base at the origin)."""

    ee_pos_m: np.ndarray
    """(3,) tool-tip position X_s."""
    ee_vel_m_s: np.ndarray
    """(3,) tool-tip velocity."""
    joint_pos_rad: np.ndarray
    """(7,) joint positions A1..A7."""
    joint_vel_rad_s: np.ndarray
    """(7,) joint velocities."""
    force_n: np.ndarray
    """(3,) F_se: force the environment exerts on the pen, from the flange F/T sensor with the pen's weight
    removed (≈ 0 in free air; +z when pressing down on the surface)."""


class IiwaSim:
    """A simulated iiwa 14 R820 with a pen, driven by Cartesian tool-tip targets."""

    JOINT_NAMES: tuple[str, ...] = tuple(f"iiwa_joint_{i}" for i in range(1, 8))
    TOOL_JOINT_NAME = "tool_joint"
    TOOL_TIP_LINK_NAME = "tool_tip"
    URDF_PATH: Path = Path(__file__).resolve().parent / "urdf" / "iiwa14_r820.urdf"

    def __init__(self, cfg: RobotConfig) -> None:
        self.cfg = cfg
        self.material = get_material(cfg.surface)
        self.urdf_path: Path = self.URDF_PATH
        self._client = pb.connect(pb.GUI if cfg.gui else pb.DIRECT)
        self._ik_client = pb.connect(pb.DIRECT)
        logger.debug(
            "IiwaSim: physics client %d, IK client %d, surface %s", self._client, self._ik_client, cfg.surface
        )
        try:
            self._setup()
        except Exception:
            self.close()
            raise
        self.reset()

    # --- construction ---------------------------------------------------------------------------------

    def _setup(self) -> None:
        c = self._client
        pb.resetSimulation(physicsClientId=c)
        pb.setPhysicsEngineParameter(
            fixedTimeStep=self.cfg.physics_dt_s, deterministicOverlappingPairs=1, physicsClientId=c
        )
        pb.setGravity(0.0, 0.0, -GRAVITY_M_S2, physicsClientId=c)
        flags = pb.URDF_USE_INERTIA_FROM_FILE | pb.URDF_USE_IMPLICIT_CYLINDER
        self._robot = pb.loadURDF(str(self.urdf_path), useFixedBase=True, flags=flags, physicsClientId=c)
        self._twin = pb.loadURDF(
            str(self.urdf_path), useFixedBase=True, flags=flags, physicsClientId=self._ik_client
        )

        by_name = {}
        for j in range(pb.getNumJoints(self._robot, physicsClientId=c)):
            info = pb.getJointInfo(self._robot, j, physicsClientId=c)
            by_name[info[1].decode()] = info
        missing = [n for n in (*self.JOINT_NAMES, self.TOOL_JOINT_NAME) if n not in by_name]
        if missing:
            raise ValueError(f"{self.urdf_path.name} lacks joints {missing}")
        arm = [by_name[n] for n in self.JOINT_NAMES]
        self._joint_ids = [int(info[0]) for info in arm]
        self._zero_vel = [[0.0] for _ in self._joint_ids]
        self.lower_rad = np.array([info[8] for info in arm])
        self.upper_rad = np.array([info[9] for info in arm])
        self.effort_limit_n_m = np.array([info[10] for info in arm])
        self.velocity_limit_rad_s = np.array([info[11] for info in arm])
        self._tool_link = int(by_name[self.TOOL_JOINT_NAME][0])
        tips = [int(i[0]) for i in by_name.values() if i[12].decode() == self.TOOL_TIP_LINK_NAME]
        if not tips:
            raise ValueError(f"{self.urdf_path.name} lacks link {self.TOOL_TIP_LINK_NAME!r}")
        self._tip_link = tips[0]

        rest = np.asarray(self.cfg.rest_posture_rad, dtype=float)
        if np.any(rest < self.lower_rad) or np.any(rest > self.upper_rad):
            raise ValueError(f"rest_posture_rad {tuple(rest)} lies outside the joint limits")
        self._rest = rest
        # IK arguments as lists once (PyBullet takes sequences; converting every call costs ~5 µs)
        self._ik_lower, self._ik_upper = self.lower_rad.tolist(), self.upper_rad.tolist()
        self._ik_ranges, self._ik_rest = (self.upper_rad - self.lower_rad).tolist(), rest.tolist()

        # F/T sensor at the flange; the pen (and the massless tip frame) hang below it.
        pb.enableJointForceTorqueSensor(self._robot, self._tool_link, True, physicsClientId=c)
        self._tool_mass_kg = sum(
            pb.getDynamicsInfo(self._robot, link, physicsClientId=c)[0]
            for link in (self._tool_link, self._tip_link)
        )
        # Bullet multiplies the two bodies' friction coefficients: a pen coefficient of 1 makes the
        # material's value the contact's. The pen itself stays rigid (Bullet's default stiffness).
        pb.changeDynamics(self._robot, self._tool_link, lateralFriction=1.0, physicsClientId=c)
        pb.changeDynamics(self._robot, self._tip_link, lateralFriction=1.0, physicsClientId=c)

        self.surface_id: int | None = None
        m = self.material
        self._nonlinear_contact = m.has_surface and m.hunt_crossley_exponent is not None
        if self.material.has_surface:
            self.surface_id = self._make_surface()

    def _make_surface(self) -> int:
        """A static box whose top face is at surface_top_z_m, with the material's contact law."""
        c, cfg, m = self._client, self.cfg, self.material
        half = [cfg.surface_size_m[0] / 2, cfg.surface_size_m[1] / 2, _SURFACE_THICKNESS_M / 2]
        col = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=half, physicsClientId=c)
        rgba = {
            "hard_silicon": [0.3, 0.5, 0.9, 1],
            "soft_silicon": [0.5, 0.8, 1.0, 1],
            "sponge": [0.95, 0.85, 0.3, 1],
        }
        vis = pb.createVisualShape(
            pb.GEOM_BOX, halfExtents=half, rgbaColor=rgba.get(m.name, [0.7, 0.7, 0.7, 1]), physicsClientId=c
        )
        pos = [
            cfg.surface_center_m[0],
            cfg.surface_center_m[1],
            cfg.surface_top_z_m - _SURFACE_THICKNESS_M / 2,
        ]
        body = pb.createMultiBody(
            baseMass=0.0,
            baseCollisionShapeIndex=col,
            baseVisualShapeIndex=vis,
            basePosition=pos,
            physicsClientId=c,
        )
        stiffness, damping = m.contact_coefficients(0.0)
        pb.changeDynamics(
            body,
            -1,
            contactStiffness=stiffness,
            contactDamping=damping,
            lateralFriction=m.lateral_friction,
            physicsClientId=c,
        )
        return body

    # --- public API -----------------------------------------------------------------------------------

    def reset(self) -> RobotState:
        """Put the joints at the rest posture (pen down, at rest) and hold them for one settling tick."""
        self._ik_aim_offset_m = np.zeros(3)
        self._contact_depth_m = 0.0  # the pen's indentation at the last physics step (Hunt–Crossley)
        # Last full IK solution and its target, their change since the solve before, the Jacobian's
        # pseudo-inverse there, and the ticks since that solve (ik_every_ticks > 1 only).
        self._ik_q: np.ndarray | None = None
        self._ik_x = np.zeros(3)
        self._ik_dq, self._ik_dx = np.zeros(7), np.zeros(3)
        self._ik_J_pinv = np.zeros((7, 3))
        self._ik_tick = 0
        self._ik_pending: tuple[np.ndarray, np.ndarray] | None = None  # an IK call awaiting refinement
        for j, q in zip(self._joint_ids, self._rest, strict=True):
            pb.resetJointState(self._robot, j, float(q), 0.0, physicsClientId=self._client)
        self._q_from, self._q_cmd = self._rest.copy(), self._rest.copy()
        # One tick of holding gives the F/T sensor a reading of the resting pen; then restore the exact pose.
        self._advance()
        for j, q in zip(self._joint_ids, self._rest, strict=True):
            pb.resetJointState(self._robot, j, float(q), 0.0, physicsClientId=self._client)
        return self.state()

    def home_tool_pos_m(self) -> np.ndarray:
        """Tool-tip position at the rest posture (world, m)."""
        return self._forward_kinematics(self._rest)[0]

    def command(self, x_target_m: np.ndarray) -> np.ndarray:
        """Aim the tool tip at `x_target_m` (world, m) with the pen down; returns the joint targets sent.

        IK gives the joints (7th DoF resolved toward the rest posture); they are clipped to the position
        limits and to at most velocity limit × control_dt from the current joints, then sent with
        POSITION_CONTROL within the effort limits.
        """
        x_target = np.asarray(x_target_m, dtype=float)
        if x_target.shape != (3,) or not np.isfinite(x_target).all():
            raise ValueError(f"x_target_m must be 3 finite numbers, got {x_target_m!r}")
        q_now = self._joint_positions()
        if self.cfg.ik_every_ticks == 1:
            q_ik = self._solve_ik(x_target, q_now)
        else:
            q_ik = self._ik_between_solves(x_target, q_now)
        # 1 % below the datasheet limit: PyBullet's position motor steps slightly past its target, and the
        # measured joint speed must stay within the iiwa's limits (tests/test_limits_e2e.py).
        step_max = JOINT_SPEED_MARGIN * self.velocity_limit_rad_s * self.cfg.control_dt_s
        q_cmd = clip(q_ik, q_now - step_max, q_now + step_max)
        q_cmd = clip(q_cmd, self.lower_rad, self.upper_rad)
        self._q_from, self._q_cmd = q_now, q_cmd
        return q_cmd

    def step(self) -> RobotState:
        """Advance one control tick (cfg.substeps physics steps) and read the sensors."""
        self._advance()
        return self.state()

    def state(self) -> RobotState:
        """The current sensor readings."""
        c = self._client
        joints = pb.getJointStates(self._robot, self._joint_ids, physicsClientId=c)
        tip = pb.getLinkState(
            self._robot, self._tip_link, computeLinkVelocity=1, computeForwardKinematics=1, physicsClientId=c
        )
        return RobotState(
            ee_pos_m=np.array(tip[4]),
            ee_vel_m_s=np.array(tip[6]),
            joint_pos_rad=np.array([s[0] for s in joints]),
            joint_vel_rad_s=np.array([s[1] for s in joints]),
            force_n=self._environment_force_n(),
        )

    def tool_rotation(self) -> np.ndarray:
        """(3, 3) world rotation of the tool frame (its z axis runs along the pen, away from the flange)."""
        tool = pb.getLinkState(
            self._robot, self._tool_link, computeForwardKinematics=1, physicsClientId=self._client
        )
        return np.array(pb.getMatrixFromQuaternion(tool[5])).reshape(3, 3)

    def close(self) -> None:
        """Disconnect both physics clients (safe to call twice)."""
        for name in ("_client", "_ik_client"):
            cid = getattr(self, name, None)
            if cid is not None and cid >= 0 and pb.isConnected(cid):
                pb.disconnect(physicsClientId=cid)
            setattr(self, name, None)

    def __enter__(self) -> IiwaSim:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- internals ------------------------------------------------------------------------------------

    def _advance(self) -> None:
        """One control tick; the joint targets ramp from the joints at command() to the targets sent."""
        n = self.cfg.substeps
        ramp_rad = self._q_cmd - self._q_from
        qd_ff = ramp_rad / self.cfg.control_dt_s
        for k in range(n):
            self._send(self._q_from + ramp_rad * (k + 1) / n, qd_ff)
            if k == n - 1:
                pen_vel_before = self._pen_com_velocity()
            if self._nonlinear_contact:
                self._update_contact_law()
            pb.stepSimulation(physicsClientId=self._client)
        # The pen's acceleration over the last physics step, to remove its inertia from the F/T reading.
        self._pen_accel_m_s2 = (self._pen_com_velocity() - pen_vel_before) / self.cfg.physics_dt_s
        self._q_from = self._q_cmd  # a step without a new command holds the last targets

    def _update_contact_law(self) -> None:
        """Give the surface the secant stiffness and damping of its contact law at the pen's indentation
        (common.materials: a Hunt–Crossley material's K and D depend on the depth).

        The pen's contact points are those of the last collision pass, one physics step old, and the
        solver's implicit step acts one step later still: the depth used is theirs extrapolated two steps
        ahead at its last rate (against the law over a 0.5 s press-and-lift to 3 mm, rms error 2–6 % of the
        force at 2 mm without that, 0.3–0.4 % with it). Only the pen's contacts count: the workspace box
        keeps the arm's links above the surface."""
        c = self._client
        points = pb.getContactPoints(
            bodyA=self.surface_id, bodyB=self._robot, linkIndexB=self._tool_link, physicsClientId=c
        )
        depth_m = max((-p[8] for p in points), default=0.0)  # contactDistance < 0 while penetrating
        ahead_m = max(0.0, depth_m + 2.0 * (depth_m - self._contact_depth_m)) if depth_m > 0.0 else 0.0
        self._contact_depth_m = depth_m
        stiffness, damping = self.material.contact_coefficients(ahead_m)
        pb.changeDynamics(
            self.surface_id, -1, contactStiffness=stiffness, contactDamping=damping, physicsClientId=c
        )

    def _pen_com_velocity(self) -> np.ndarray:
        link = pb.getLinkState(
            self._robot, self._tool_link, computeLinkVelocity=1, physicsClientId=self._client
        )
        return np.array(link[6])

    def _joint_positions(self) -> np.ndarray:
        joints = pb.getJointStates(self._robot, self._joint_ids, physicsClientId=self._client)
        return np.array([s[0] for s in joints])

    def _send(self, q_rad: np.ndarray, qd_rad_s: np.ndarray) -> None:
        vmax_all = JOINT_SPEED_MARGIN * self.velocity_limit_rad_s  # the motors' own cap, with the same margin
        # Python floats in one conversion per array (the same values as float() of each element)
        for j, q, qd, effort, vmax in zip(
            self._joint_ids,
            q_rad.tolist(),
            qd_rad_s.tolist(),
            self.effort_limit_n_m.tolist(),
            vmax_all.tolist(),
            strict=True,
        ):
            pb.setJointMotorControl2(
                self._robot,
                j,
                pb.POSITION_CONTROL,
                targetPosition=q,
                targetVelocity=qd,
                force=effort,
                maxVelocity=vmax,
                positionGain=_POSITION_GAIN,
                velocityGain=1.0,
                physicsClientId=self._client,
            )

    def _set_twin(self, q: np.ndarray) -> None:
        """Put the kinematic twin at joints q, at rest (one call for all joints: ~3 µs against ~10)."""
        pb.resetJointStatesMultiDof(
            self._twin,
            self._joint_ids,
            [[x] for x in q.tolist()],
            self._zero_vel,
            physicsClientId=self._ik_client,
        )

    def _forward_kinematics(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Tool-tip position and tool z axis at joints q, on the kinematic twin."""
        self._set_twin(q)
        tip = pb.getLinkState(
            self._twin, self._tip_link, computeForwardKinematics=1, physicsClientId=self._ik_client
        )
        rot = np.array(pb.getMatrixFromQuaternion(tip[5])).reshape(3, 3)
        return np.array(tip[4]), rot[:, 2]

    def _ik_call(self, x_aim: np.ndarray, q_start: np.ndarray) -> np.ndarray:
        """One PyBullet null-space IK solve from q_start toward x_aim with the pen down."""
        self._set_twin(q_start)
        return np.array(
            pb.calculateInverseKinematics(
                self._twin,
                self._tip_link,
                x_aim.tolist(),
                TOOL_DOWN_QUAT_XYZW,
                lowerLimits=self._ik_lower,
                upperLimits=self._ik_upper,
                jointRanges=self._ik_ranges,
                restPoses=self._ik_rest,
                maxNumIterations=_IK_ITERATIONS,
                residualThreshold=_IK_RESIDUAL_M,
                physicsClientId=self._ik_client,
            )
        )

    def _solve_ik(self, x_target: np.ndarray, q_start: np.ndarray) -> np.ndarray:
        """Null-space IK from q_start, re-aimed by its own residual to remove PyBullet's null-space bias."""
        offset = self._ik_aim_offset_m  # the bias varies slowly with the pose: start from the last one
        best_q, best_err_m, best_offset = q_start, np.inf, np.zeros(3)
        for _ in range(_IK_OUTER_ITERATIONS):
            q = self._ik_call(x_target + offset, q_start)
            residual = x_target - self._forward_kinematics(q)[0]
            err_m = vector_norm(residual)
            if err_m < best_err_m:
                best_q, best_err_m, best_offset = q, err_m, offset
            if err_m < _IK_RESIDUAL_M:
                break
            offset = offset + residual
            norm = vector_norm(offset)
            if norm > _IK_MAX_AIM_OFFSET_M:  # out of reach: re-aiming would only run away
                offset = offset * (_IK_MAX_AIM_OFFSET_M / norm)
        self._ik_aim_offset_m = best_offset if best_err_m < _IK_MAX_AIM_OFFSET_M else np.zeros(3)
        return best_q

    def _ik_between_solves(self, x_target: np.ndarray, q_now: np.ndarray) -> np.ndarray:
        """IK for a loop faster than the IK (ik_every_ticks = N > 1), its cost spread so no tick is slow.

        Every tick: the last solution's joint-space trend (so the next solve, with its null-space pull
        toward the rest pose, continues it without a jump) plus a first-order Jacobian correction for where
        the target left that trend. Every N ticks one IK call for the tick's target; on the next tick its
        residual is removed with the Jacobian (instead of `_solve_ik`'s re-aimed calls) and it becomes the
        new base. The first command solves fully.
        """
        N = self.cfg.ik_every_ticks
        if self._ik_q is None:
            self._ik_q, self._ik_x = self._solve_ik(x_target, q_now), x_target.copy()
            self._ik_J_pinv = self._position_jacobian_pinv(self._ik_q)
            self._ik_tick = 0
        elif self._ik_pending is not None:  # refine last tick's IK call; it becomes the base
            q_raw, x_raw = self._ik_pending
            self._ik_pending = None
            tip_m, _ = self._forward_kinematics(q_raw)  # leaves the twin at q_raw for the Jacobian
            J_pinv = self._position_jacobian_pinv(q_raw, twin_at_q=True)
            q_sol = q_raw + J_pinv @ (x_raw - tip_m)
            self._ik_dq, self._ik_dx = q_sol - self._ik_q, x_raw - self._ik_x
            self._ik_q, self._ik_x, self._ik_J_pinv = q_sol, x_raw, J_pinv
            self._ik_tick = 1
        elif self._ik_tick >= N:  # one IK call for this tick's target, refined next tick
            self._ik_pending = (
                self._ik_call(x_target, q_now),
                x_target.copy(),
            )  # refinement removes the bias
        frac = self._ik_tick / N
        self._ik_tick += 1
        x_trend = self._ik_x + self._ik_dx * frac
        return self._ik_q + self._ik_dq * frac + self._ik_J_pinv @ (x_target - x_trend)

    def _position_jacobian_pinv(
        self, q: np.ndarray, damping: float = 1e-3, twin_at_q: bool = False
    ) -> np.ndarray:
        """(7, 3): joint motion per tool-tip displacement that keeps the tool's orientation, to first order.

        The position columns of the damped pseudo-inverse Jᵀ (J Jᵀ + λ² I)⁻¹ of the full 6×7 tool-tip
        Jacobian (linear over angular rows) at q: a displacement asked with zero rotation, so the pen stays
        vertical between IK solves.
        """
        if not twin_at_q:
            self._set_twin(q)
        zeros = [0.0] * len(self._joint_ids)
        J_lin, J_ang = pb.calculateJacobian(
            self._twin,
            self._tip_link,
            [0.0, 0.0, 0.0],
            q.tolist(),
            zeros,
            zeros,
            physicsClientId=self._ik_client,
        )
        J = np.vstack([np.asarray(J_lin), np.asarray(J_ang)])
        return (J.T @ np.linalg.inv(J @ J.T + damping**2 * np.eye(6)))[:, :3]

    def _environment_force_n(self) -> np.ndarray:
        """F_se from the flange sensor with the pen's weight and inertia removed, world frame.

        PyBullet reports the reaction on `tool_joint` in the tool frame as the force the parent (flange)
        exerts on the child (pen). Newton for the pen, f_flange + m g + F_env = m a, gives
        F_env = m a − f_flange − m g (checked: pressing down on the surface gives +z). The inertial term
        matters only in fast free-air moves (≈ 0.2 N at full joint speed without it; mN on the task).
        """
        c = self._client
        reaction = pb.getJointState(self._robot, self._tool_link, physicsClientId=c)[2]
        f_flange = self.tool_rotation() @ np.asarray(reaction[:3])
        weight = np.array([0.0, 0.0, -GRAVITY_M_S2 * self._tool_mass_kg])
        return self._tool_mass_kg * self._pen_accel_m_s2 - f_flange - weight

"""An independent multibody plant in MuJoCo, generated from the robot description.

The mechanism (:func:`build_mjcf`):

* one arm per motor (n >= 3) on a hinge joint about the motor axes v_i through P_Ai (axis
  -v_i in MuJoCo's sense, so that a positive q or torque raises the elbow,
  par4's convention);
* each forearm a rod on a ball joint at the elbow;
* each loop closed by a ``connect`` equality constraint between the forearm's
  end and the plate attachment P_Ci;
* the plate on three slide joints (the parallelogram forearms of the real
  robot keep it from rotating).

Under the paper's assumptions (no gravity, no friction, forearm inertia
neglected, half the forearm mass at each end) the masses go where the
simplified model puts them: m_f / 2 at each elbow (on the arm body, so it adds
m_f l_A^2 / 2 to the arm's inertia about its axis, eq 8), the motor inertia as
joint armature, I_arm as the arm body's inertia about the motor axis, and
m_tp + n m_f / 2 on the plate (eq 10).  The forearm bodies carry 1e-6 kg and
1e-9 kg m^2 (MuJoCo needs positive inertia on moving bodies): 1e-6 of the
model's inertia, far below the constraint softness that limits agreement
(about 1e-4, ``docs/validation.md``).

The realism options of :class:`MujocoOptions` (all off by default) go beyond
the paper's assumptions.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from par4.errors import ConfigError, ForwardKinematicsError
from par4.model import kinematics
from par4.model.robot import Robot, load_robot
from par4.plants.base import PlantType

__all__ = ["MujocoOptions", "build_mjcf", "MujocoPlant", "MujocoRun", "MUJOCO", "MAX_VIOLATION", "options_from_pairs"]

#: Largest loop-closure error [m] accepted along a run (default of
#: ``MujocoOptions.max_violation``); beyond it the run stops with status
#: ``constraint_violated``.
MAX_VIOLATION = 1e-6


@dataclass(frozen=True)
class MujocoOptions:
    """Options of the MuJoCo plant.  Everything beyond the paper is off by default.

    Parameters
    ----------
    gravity : float
        Gravitational acceleration along -z [m/s^2] (0; 9.81 for Earth).
    forearm_inertia : bool
        Forearms as uniform rods with their distributed mass m_f and inertia
        m_f l_B^2 / 12 about their centre, instead of half the mass at each end.
    payload : float
        Extra mass on the plate [kg] (0).
    viscous : float
        Viscous friction at each motor [N m s/rad] (0).
    coulomb : float
        Coulomb friction at each motor [N m] (0).
    encoder_counts : int
        Encoder resolution [counts/rev]; 0 means exact joint angles.  With an
        encoder or noise the controller sees X = FK(q measured) and X' from the
        difference of successive measured poses.
    noise_std : float
        Standard deviation of white joint-angle noise [rad] (0).
    seed : int
        Seed of the measurement noise.
    delay : int
        Control delay in controller samples: the torque computed at sample k
        is applied at sample k + delay (zero torque before).
    timeconst : float
        solref time constant of the loop constraints [s] (2e-4; must be at
        least 2 dt for MuJoCo's stability, which par4 does not enforce).
    max_violation : float
        Loop-closure error [m] that stops a run (1e-6).
    robot : str
        A robot file or name the plant is built from (its masses and
        inertias; the geometry must be the scenario robot's); empty: the
        scenario's robot.  The controller's model is always the scenario's
        robot, so a controller with an identified robot file
        (``--robot ID/robot.toml``) runs on the plant of ``robot=par4``.
    """

    gravity: float = 0.0
    forearm_inertia: bool = False
    payload: float = 0.0
    viscous: float = 0.0
    coulomb: float = 0.0
    encoder_counts: int = 0
    noise_std: float = 0.0
    seed: int = 0
    delay: int = 0
    timeconst: float = 2e-4
    max_violation: float = MAX_VIOLATION
    robot: str = ""

    def __post_init__(self):
        w = "mujoco"
        if not isinstance(self.robot, str):
            raise ConfigError(f"{w}.robot = {self.robot!r}: expected a robot file or name (text)")
        for name in ("gravity", "payload", "viscous", "coulomb", "noise_std"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise ConfigError(f"{w}.{name} = {v!r}: expected a finite number >= 0")
            object.__setattr__(self, name, float(v))
        for name in ("encoder_counts", "seed", "delay"):
            v = getattr(self, name)
            if isinstance(v, float) and v.is_integer():
                v = int(v)
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise ConfigError(f"{w}.{name} = {v!r}: expected an integer >= 0")
            object.__setattr__(self, name, v)
        if self.encoder_counts and self.encoder_counts < 16:
            raise ConfigError(f"{w}.encoder_counts = {self.encoder_counts}: expected 0 (exact) or >= 16 counts/rev")
        if not isinstance(self.forearm_inertia, bool):
            raise ConfigError(f"{w}.forearm_inertia = {self.forearm_inertia!r}: expected true or false")
        for name in ("timeconst", "max_violation"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise ConfigError(f"{w}.{name} = {v!r}: expected a finite number > 0")
            object.__setattr__(self, name, float(v))

    @property
    def measured(self) -> bool:
        """Whether the controller sees encoder measurements rather than the exact state."""
        return self.encoder_counts > 0 or self.noise_std > 0

    def to_dict(self) -> dict:
        d = {f.name: getattr(self, f.name) for f in fields(self)}
        if not d["robot"]:  # the scenario's robot: the key left out
            del d["robot"]
        return d

    def plant_robot(self, robot: Robot) -> Robot:
        """The robot the plant is built from: ``robot`` (the option) or the scenario's; the geometry must match."""
        if not self.robot:
            return robot
        r = load_robot(self.robot)
        for name in ("R_b", "R_tp", "l_A", "l_B", "alpha"):
            if getattr(r, name) != getattr(robot, name):
                raise ConfigError(
                    f"mujoco.robot = {self.robot!r}: its {name} = {getattr(r, name)!r} is not the scenario robot's "
                    f"{getattr(robot, name)!r}; the plant and the controller's model must share the geometry"
                )
        return r

    @classmethod
    def from_dict(cls, data: dict, where: str = "mujoco") -> MujocoOptions:
        known = {f.name for f in fields(cls)}
        for k in data:
            if k not in known:
                raise ConfigError(f"{where}.{k}: unknown MuJoCo option; accepted: {', '.join(sorted(known))}")
        return cls(**data)


def _v(a) -> str:
    return " ".join(repr(float(x)) for x in a)


def build_mjcf(robot: Robot, options: MujocoOptions | None = None, dt: float = 1e-4) -> str:
    """The MJCF text of the robot (see the module docstring for where each mass goes)."""
    o = options or MujocoOptions()
    r = robot
    fa_mass = 1e-6
    fa_inertial = f'<inertial pos="0 0 0" mass="{fa_mass}" diaginertia="1e-9 1e-9 1e-9"/>'
    elbow_mass = r.m_f / 2
    plate_mass = r.M_tot + o.payload
    if o.forearm_inertia:
        Ic = r.m_f * r.l_B**2 / 12
        fa_inertial = (
            f'<inertial pos="{r.l_B / 2!r} 0 0" mass="{r.m_f!r}" diaginertia="{max(Ic * 1e-3, 1e-9)!r} {Ic!r} {Ic!r}"/>'
        )
        elbow_mass = 1e-6
        plate_mass = r.m_tp + o.payload
    arms, eqs, acts, sites = [], [], [], []
    for i in range(r.n):
        u, v, PA = r.u[i], r.v[i], r.P_A[i]
        n = i + 1
        arms.append(f"""
    <body name="arm{n}" pos="{_v(PA)}" xyaxes="{_v(u)} {_v(v)}">
      <joint name="motor{n}" type="hinge" axis="0 -1 0" armature="{r.I_act!r}" damping="{o.viscous!r}" frictionloss="{o.coulomb!r}"/>
      <inertial pos="{r.l_A!r} 0 0" mass="{max(elbow_mass, 1e-6)!r}" diaginertia="{max(r.I_arm, 1e-9)!r} {max(r.I_arm, 1e-9)!r} {max(r.I_arm, 1e-9)!r}"/>
      <geom type="capsule" fromto="0 0 0 {r.l_A!r} 0 0" size="0.015" rgba="0.2 0.4 0.8 1" mass="0"/>
      <body name="forearm{n}" pos="{r.l_A!r} 0 0">
        <joint name="elbow{n}" type="ball"/>
        {fa_inertial}
        <geom type="capsule" fromto="0 0 0 {r.l_B!r} 0 0" size="0.008" rgba="0.8 0.5 0.2 1" mass="0"/>
        <site name="forearm_end{n}" pos="{r.l_B!r} 0 0" size="0.01"/>
      </body>
    </body>""")
        eqs.append(
            f'<connect name="loop{n}" site1="forearm_end{n}" site2="plate_att{n}" '
            f'solref="{o.timeconst!r} 1" solimp="0.9999 0.9999 0.001 0.5 2"/>'
        )
        acts.append(f'<motor name="tau{n}" joint="motor{n}" gear="1"/>')
        sites.append(f'<site name="plate_att{n}" pos="{_v(r.R_tp * u)}" size="0.01"/>')
    # the plate's rotational inertia never enters (slides only); any positive value
    return f"""<mujoco model="par4">
  <compiler angle="radian" inertiafromgeom="false"/>
  <option timestep="{dt!r}" gravity="0 0 {-o.gravity!r}" integrator="RK4" tolerance="1e-14" iterations="100">
    <flag refsafe="disable" contact="disable"/>
  </option>
  <visual><global offwidth="640" offheight="480"/></visual>
  <worldbody>
    <light pos="0 0 1.5" dir="0 0 -1" directional="true"/>
    <geom name="base" type="cylinder" pos="0 0 0.02" size="{r.R_b * 1.15!r} 0.01" rgba="0.7 0.7 0.7 1"/>
    <camera name="front" pos="1.6 -1.6 -0.1" xyaxes="1 1 0 -0.25 0.25 1"/>{"".join(arms)}
    <body name="plate">
      <joint name="plate_x" type="slide" axis="1 0 0"/>
      <joint name="plate_y" type="slide" axis="0 1 0"/>
      <joint name="plate_z" type="slide" axis="0 0 1"/>
      <inertial pos="0 0 0" mass="{plate_mass!r}" diaginertia="1e-3 1e-3 1e-3"/>
      <geom type="cylinder" size="{r.R_tp * 1.1!r} 0.01" rgba="0.3 0.7 0.3 1" mass="0"/>
      {" ".join(sites)}
    </body>
  </worldbody>
  <equality>
    {" ".join(eqs)}
  </equality>
  <actuator>
    {" ".join(acts)}
  </actuator>
</mujoco>
"""


class MujocoPlant:
    """The MuJoCo model and data of one robot, with par4's state conventions.

    Parameters
    ----------
    robot : Robot
    options : MujocoOptions
    dt : float
        MuJoCo time step [s]; integrator RK4.
    """

    def __init__(self, robot: Robot, options: MujocoOptions | None = None, dt: float = 1e-4):
        import mujoco

        self.mj = mujoco
        self.robot = robot
        self.options = options or MujocoOptions()
        self.xml = build_mjcf(robot, self.options, dt)
        self.model = mujoco.MjModel.from_xml_string(self.xml)
        self.data = mujoco.MjData(self.model)
        m = self.model
        self.hinge_q = np.array([m.joint(f"motor{i + 1}").qposadr[0] for i in range(robot.n)])
        self.hinge_v = np.array([m.joint(f"motor{i + 1}").dofadr[0] for i in range(robot.n)])
        self.ball_q = [m.joint(f"elbow{i + 1}").qposadr[0] for i in range(robot.n)]
        self.ball_v = np.array([m.joint(f"elbow{i + 1}").dofadr[0] + j for i in range(robot.n) for j in range(3)])
        self.plate_q = m.joint("plate_x").qposadr[0]
        self.plate_v = m.joint("plate_x").dofadr[0]
        self.arm_body = [m.body(f"arm{i + 1}").id for i in range(robot.n)]
        self.end_site = [m.site(f"forearm_end{i + 1}").id for i in range(robot.n)]
        self.att_site = [m.site(f"plate_att{i + 1}").id for i in range(robot.n)]

    def reset(self, X, V) -> None:
        """Place the plate at X with velocity V, the arms and forearms consistently."""
        mj, m, d = self.mj, self.model, self.data
        r = self.robot
        X = np.asarray(X, dtype=float)
        V = np.asarray(V, dtype=float)
        q = kinematics.inverse_kinematics(r, X)
        mj.mj_resetData(m, d)
        d.qpos[self.hinge_q] = q
        d.qpos[self.plate_q : self.plate_q + 3] = X
        for adr in self.ball_q:
            d.qpos[adr : adr + 4] = (1.0, 0.0, 0.0, 0.0)
        mj.mj_kinematics(m, d)
        PC = kinematics.plate_points(r, X)
        PB = kinematics.elbow_points(r, q)
        ex = np.array([1.0, 0.0, 0.0])
        for i, adr in enumerate(self.ball_q):
            # rotate the forearm's x axis onto the elbow -> attachment direction
            R = d.xmat[self.arm_body[i]].reshape(3, 3)
            b = R.T @ ((PC[i] - PB[i]) / np.linalg.norm(PC[i] - PB[i]))
            quat = np.concatenate([[1.0 + ex @ b], np.cross(ex, b)])
            d.qpos[adr : adr + 4] = quat / np.linalg.norm(quat)
        d.qvel[self.hinge_v] = kinematics.jacobian(r, X, q) @ V
        d.qvel[self.plate_v : self.plate_v + 3] = V
        mj.mj_forward(m, d)
        # forearm rates from the loop constraints' Jacobian (least squares: no spin)
        Jeq = self._equality_jacobian()
        rest = np.setdiff1d(np.arange(m.nv), self.ball_v)
        sol, *_ = np.linalg.lstsq(Jeq[:, self.ball_v], -Jeq[:, rest] @ d.qvel[rest], rcond=None)
        d.qvel[self.ball_v] = sol
        d.ctrl[:] = 0.0
        mj.mj_forward(m, d)

    def _equality_jacobian(self) -> np.ndarray:
        d, m = self.data, self.model
        ne = int(d.ne)
        J = np.zeros((ne, m.nv))
        if d.efc_J.size == d.nefc * m.nv:  # dense
            J[:] = d.efc_J.reshape(d.nefc, m.nv)[:ne]
        else:  # sparse (CSR)
            for row in range(ne):
                start, n = d.efc_J_rowadr[row], d.efc_J_rownnz[row]
                J[row, d.efc_J_colind[start : start + n]] = d.efc_J[start : start + n]
        return J

    @property
    def time(self) -> float:
        return float(self.data.time)

    def state(self):
        """Exact plate X, X' and joint q, q' of the MuJoCo model."""
        d = self.data
        X = d.qpos[self.plate_q : self.plate_q + 3].copy()
        V = d.qvel[self.plate_v : self.plate_v + 3].copy()
        return X, V, d.qpos[self.hinge_q].copy(), d.qvel[self.hinge_v].copy()

    def acceleration(self, tau) -> np.ndarray:
        """Plate acceleration under tau at the current state (mj_forward)."""
        self.data.ctrl[:] = tau
        self.mj.mj_forward(self.model, self.data)
        return self.data.qacc[self.plate_v : self.plate_v + 3].copy()

    def step(self, tau, n: int = 1) -> None:
        self.data.ctrl[:] = tau
        for _ in range(n):
            self.mj.mj_step(self.model, self.data)

    def violation(self) -> float:
        """Largest distance between a forearm end and its plate attachment [m]."""
        d = self.data
        return float(max(np.linalg.norm(d.site_xpos[a] - d.site_xpos[b]) for a, b in zip(self.end_site, self.att_site)))

    def warnings(self) -> list[str]:
        """Names of the MuJoCo warnings raised so far."""
        out = []
        nwarn = int(self.mj.mjtWarning.mjNWARNING)
        for name, w in self.mj.mjtWarning.__members__.items():
            if int(w) < nwarn and self.data.warning[int(w)].number > 0:
                out.append(name)
        return out


def _measure(plant: MujocoPlant, rng, prev):
    """What the controller sees: (X, V, None) exact, or (FK of encoder-quantised, noisy angles, X' estimate, angles)."""
    X, V, q, qd = plant.state()
    o = plant.options
    if not o.measured:
        return X, V, None
    qm = q.copy()
    if o.noise_std:
        qm = qm + rng.normal(scale=o.noise_std, size=q.size)
    if o.encoder_counts:
        res = 2 * math.pi / o.encoder_counts
        qm = np.round(qm / res) * res
    Xm = kinematics.forward_kinematics(plant.robot, qm, X0=prev[0] if prev else X, max_residual=0.05)
    Vm = (Xm - prev[0]) / prev[1] if prev else V
    return Xm, Vm, qm


class MujocoRun:
    """The MuJoCo plant during one run: the model, the measurement state, the loop-closure errors."""

    def __init__(self, scenario, X0, V0):
        s = scenario.settings
        self.options = scenario.mujoco
        self.plant = MujocoPlant(self.options.plant_robot(scenario.robot), self.options, s.dt)
        self.plant.reset(X0, V0)
        self.rng = np.random.default_rng(self.options.seed)
        self.prev = None
        self.hold_dt = s.hold_steps * s.dt
        self.violation: list[float] = []
        #: the measured angles the controller saw at each sample (held between controller samples)
        self.q_meas: list[np.ndarray] = []
        self.q_seen: np.ndarray | None = None
        self.message = ""
        self.code_status = "plant_error"


def mujoco_observe(run, X, V):
    """The exact plate state of the MuJoCo model."""
    d, p = run.plant.data, run.plant
    X[:] = d.qpos[p.plate_q : p.plate_q + 3]
    V[:] = d.qvel[p.plate_v : p.plate_v + 3]


def mujoco_joints(run, k, q, qd, o_q, o_qd):
    """MuJoCo's own hinge angles and rates (not the inverse kinematics)."""
    d, p = run.plant.data, run.plant
    o_q[k] = d.qpos[p.hinge_q]
    o_qd[k] = d.qvel[p.hinge_v]
    if run.q_seen is not None:
        run.q_meas.append(run.q_seen)


def mujoco_measure(run, k, t, X, V, Xm, Vm):
    """-1 with exact measurement; else the pose from noisy, quantised encoders (forward kinematics)."""
    if not run.options.measured:
        return -1
    try:
        xm, vm, run.q_seen = _measure(run.plant, run.rng, run.prev)
    except ForwardKinematicsError as exc:
        run.message = f"the measured pose has no solution at t = {t:.6g} s: {exc}"
        run.code_status = "left_workspace"
        return 6
    run.prev = (xm, run.hold_dt)
    Xm[:] = xm
    Vm[:] = vm
    return 0


def mujoco_accel(run, J, M, C, V, tau, rhs, acc):
    """Plate acceleration under tau at the current state (mj_forward)."""
    acc[:] = run.plant.acceleration(tau)


def mujoco_check(run, k, t):
    """Stop when a loop-closure error exceeds ``max_violation``."""
    v = run.plant.violation()
    run.violation.append(v)
    if v > run.options.max_violation:
        run.message = (
            f"loop-closure error {v:.3g} m exceeded max_violation = {run.options.max_violation:g} m "
            f"at t = {t:.6g} s (arm {_worst_arm(run.plant) + 1})"
        )
        run.code_status = "constraint_violated"
        return 4
    return 0


def mujoco_step(run, k, t, dt, hold, geo, consts, g, sat, ref, X, V, acc, tau_cmd, tau, info):
    """One MuJoCo RK4 step under the held torque; stop on a MuJoCo warning."""
    run.plant.step(tau)
    warns = run.plant.warnings()
    if warns:
        run.message = f"MuJoCo warned {', '.join(warns)} during the step from t = {t:.6g} s"
        run.code_status = "plant_error"
        return 5
    return 0


def _check_mujoco(scenario) -> None:
    s = scenario.settings
    if s.hold_steps == 0:
        raise ConfigError("simulation.control_dt = 0: the MuJoCo plant needs sampled control (control_dt >= dt)")
    if s.method != "rk4":
        raise ConfigError(f"simulation.method = {s.method!r}: the MuJoCo plant steps with its own RK4; use rk4")
    scenario.mujoco.plant_robot(scenario.robot)  # a mujoco.robot that does not load or match: refused before the run


MUJOCO = PlantType(
    name="mujoco",
    hooks={
        "observe": mujoco_observe,
        "joints": mujoco_joints,
        "measure": mujoco_measure,
        "accel": mujoco_accel,
        "check": mujoco_check,
        "step": mujoco_step,
    },
    build=MujocoRun,
    compiled=False,
    check_scenario=_check_mujoco,
    delay=lambda scenario: scenario.mujoco.delay,
    stop_message=lambda run, code: run.message,
    status=lambda run, code: run.code_status,
    extras=lambda run, samples: {
        "constraint_violation": np.array(run.violation[:samples]),
        **({"q_meas": np.array(run.q_meas[:samples]).reshape(-1, run.plant.robot.n)} if run.options.measured else {}),
    },
    completed=lambda scenario: f"completed {scenario.settings.n_steps} MuJoCo RK4 steps of {scenario.settings.dt:g} s",
)


def _worst_arm(plant: MujocoPlant) -> int:
    d = plant.data
    errs = [np.linalg.norm(d.site_xpos[a] - d.site_xpos[b]) for a, b in zip(plant.end_site, plant.att_site)]
    return int(np.argmax(errs))


def options_from_pairs(pairs: list[str]) -> MujocoOptions:
    """Parse ``KEY=VALUE`` strings (the CLI's ``--mujoco``) into options."""
    kw: dict[str, Any] = {}
    known = {f.name: f for f in fields(MujocoOptions)}
    for p in pairs:
        key, sep, val = p.partition("=")
        key = key.strip()
        if not sep or key not in known:
            raise ConfigError(f"--mujoco {p!r}: expected KEY=VALUE with KEY one of {', '.join(known)}")
        v = val.strip().lower()
        if key == "robot":
            kw[key] = val.strip()
        elif key == "forearm_inertia":
            if v not in ("true", "false", "1", "0"):
                raise ConfigError(f"--mujoco {p!r}: expected forearm_inertia=true or false")
            kw[key] = v in ("true", "1")
        else:
            whole = key in ("encoder_counts", "seed", "delay")
            try:
                kw[key] = int(v) if whole else float(v)
            except ValueError:
                kind = "a whole number (an integer)" if whole else "a number"
                raise ConfigError(f"--mujoco {p!r}: {key} expects {kind}") from None
    return MujocoOptions(**kw)

"""The exported controller's step, as numba-compilable Python: what the C library runs.

One sample of the controller exactly as the closed loop computes it around
the MuJoCo plant with encoders (:func:`par4.plants.mujoco.mujoco_measure`
and :func:`par4.simulation.loop.loop_body`): the plate pose by forward
kinematics from the measured angles (Gauss-Newton on the loop closures,
from the previous measured pose), the velocity estimate from successive
poses over the control period, the model terms at the measured state
(:func:`par4.model.terms.checked_model_terms`, with its workspace,
singularity, finiteness and speed checks), the reference row, and the
loop's own :func:`par4.simulation.loop.command` (the law, the distribution
of eq 18, the saturation), or, for a law with a state
(:class:`par4.control.Controller` ``update``), the loop's
:func:`par4.simulation.loop.stateful_command` with the law's state kept in
the caller's state buffer.

The functions here read the export's constants through global names
(``GEO``, ``CONSTS``, ``GAINS``, ``REF``, ...), which
:mod:`par4.export.build` binds for one scenario before compiling them, as
:mod:`par4.simulation.kernels` does for the loop.  Run by the interpreter
(:func:`reference_step`), the same source is the Python reference of the
library's ``step``.

The controller's state is a flat float64 buffer the caller owns
(:data:`STATE_FIELDS`, then a law's state and its carry:
:func:`state_length`); the scratch arrays of one call live in a second
buffer (``work``, :func:`work_length` doubles), which the C interface puts
on the caller's stack.
"""

from __future__ import annotations

import math
from typing import Any

from numba import types
from numba.core.extending import intrinsic

from par4.model.terms import arm_vectors, checked_model_terms, cofactor_solve
from par4.simulation import loop

__all__ = [
    "STATE_FIELDS",
    "STATE_HEADER",
    "STATE_MAGIC",
    "FAULTS",
    "FAULT_WORDS",
    "work_length",
    "state_length",
    "carry_length",
    "CARRY_FIELDS",
    "offset",
    "init_kernel",
    "step_kernel",
    "forward_kinematics_into",
    "init_arrays",
    "step_arrays",
    "sample",
    "bindings",
    "KERNEL_FUNCTIONS",
]

#: The state buffer's fields (name, doubles), in order; a law's own state follows them.
STATE_FIELDS = (
    ("magic", 1),  # STATE_MAGIC once initialised
    ("samples", 1),  # steps taken since init (0 before the first)
    ("t_prev", 1),  # time of the last step [s]
    ("fault", 1),  # the latched fault code (0: none)
    ("X_prev", 3),  # the measured plate pose of the last step (init: FK of q0) [m]
    ("V_est", 3),  # the velocity estimate of the last step [m/s]
    ("law_len", 1),  # doubles of law state after the header (0 for a stateless law)
)
#: What a law with a state carries from one step to the next after its state (name, doubles for n motors): the
#: last step's force F, distributed torques tau_cmd and saturated torques tau, which an update run before the
#: command sees (zeros at the first step), as the loop's work buffers carry them.
CARRY_FIELDS = (("F", lambda n: 3), ("tau_cmd", lambda n: n), ("tau", lambda n: n))
#: Doubles before the law's state.
STATE_HEADER = sum(n for _, n in STATE_FIELDS)
#: Written into ``magic`` by init: 'P4C1' as a number (layout version 1).
STATE_MAGIC = 1345602353.0

#: Fault codes of step and init (0 is none), their names and words.
FAULTS = {
    0: ("PAR4_OK", "no fault"),
    1: ("PAR4_FAULT_NOT_INITIALISED", "the state was not initialised by par4_controller_init"),
    2: ("PAR4_FAULT_NONFINITE_INPUT", "a measured angle or the time is not finite"),
    3: ("PAR4_FAULT_TIME", "the time did not advance by the control period"),
    4: ("PAR4_FAULT_FK", "forward kinematics did not converge: no plate pose closes the loops for these angles"),
    5: ("PAR4_FAULT_WORKSPACE", "the measured pose is outside the reachable workspace"),
    6: ("PAR4_FAULT_SINGULAR", "the measured pose is at or near a singularity of an arm"),
    7: ("PAR4_FAULT_SPEED", "the estimated plate speed is over the limit"),
    8: ("PAR4_FAULT_NONFINITE_STATE", "the estimated state or the model terms are not finite"),
    9: ("PAR4_FAULT_NONFINITE_OUTPUT", "the law gave a torque that is not finite"),
    10: ("PAR4_FAULT_INTERNAL", "the compiled step raised an internal error"),
    11: ("PAR4_FAULT_BAD_POINTER", "a null or misaligned pointer (the state must be aligned for double)"),
    12: ("PAR4_FAULT_NONFINITE_LAW_STATE", "the law's own state became non-finite after its update"),
}
FAULT_WORDS = {code: words for code, (_, words) in FAULTS.items()}

# Bound per export by par4.export.build (placeholders here).
GEO: Any = None
CONSTS: Any = None
GAINS: Any = None
REF: Any = None
V_START: Any = None
X_START: Any = None
N_ARMS = 4
N_REF = 1
SAT = 0
PERIOD = 1e-3
TIME_TOL = 1e-6
FK_TOL = 1e-13
FK_MAX_ITER = 50
FK_MAX_RESIDUAL = 0.05
COMMAND = loop.command
# A law with a state: STATE_COMMAND is the loop's stateful_command bound for it (a constant STATEFUL, so numba
# drops the branch of the other kind before typing it); STATE0 its initial state, written by init.
STATEFUL = False
STATE_COMMAND = loop.stateful_command
STATE0: Any = None
LAW_LEN = 0
REF_COLS = 9  # columns of the reference table: 9, and 2 n more (the motor angles and rates) for a torque law
# offsets into the state and work buffers (:func:`bindings`), placeholders here
STATE_LEN = S_HEADER = S_MAGIC = S_SAMPLES = S_T_PREV = S_FAULT = S_X_PREV = S_V_EST = S_LAW_LEN = 0
S_LAW = S_CARRY = 0
W_Q = W_QD = W_JQN = W_J = W_JD = W_M = W_C = W_G = W_Y = W_F = W_JDV = W_INFO = W_TAU_CMD = W_REF = W_X = W_V = 0
W_CENTRES = W_QA = W_S = 0
STATE_MAGIC_VALUE = 0.0

# The offsets of the work buffer's arrays (doubles), for n arms: (name, size) in order; a law with a state
# adds its motor angles and a copy of its state (committed to the state buffer when the step succeeds).


def _work_layout(n, law_len=0, ref_cols=9, stateful=False):
    return (
        ("q", 2 * n),  # cos q, sin q (terms.model_terms)
        ("qd", n),
        ("jqn", n),
        ("J", 3 * n),
        ("Jd", 3 * n),
        ("M", 9),
        ("C", 9),
        ("G", 9),
        ("y", 3),
        ("F", 3),
        ("jdv", n),
        ("info", 2),
        ("tau_cmd", n),
        ("ref", ref_cols),
        ("X", 3),
        ("V", 3),
        ("centres", 3 * n),
        ("qa", n if stateful else 0),
        ("s", law_len if stateful else 0),
    )


def work_length(n: int, law_len: int = 0, ref_cols: int = 9, stateful: bool = False) -> int:
    """Doubles of the work buffer for an n-armed robot (and a law's state of ``law_len``, a reference's columns)."""
    return sum(s for _, s in _work_layout(n, law_len, ref_cols, stateful))


def carry_length(n: int) -> int:
    """Doubles a law with a state carries after its state (:data:`CARRY_FIELDS`) for n motors."""
    return sum(size(n) for _, size in CARRY_FIELDS)


def state_length(law_len: int = 0, n: int = 0, stateful: bool = False) -> int:
    """Doubles of the state buffer: the header, then for a law with a state its ``law_len`` and the carry."""
    return STATE_HEADER + (law_len + carry_length(n) if stateful else 0)


def offset(name: str, n: int, law_len: int = 0, ref_cols: int = 9, stateful: bool = False) -> int:
    """Offset (doubles) of a work array, or of a state field (``n`` and the rest unused for those)."""
    at = 0
    for f, size in STATE_FIELDS:
        if f == name:
            return at
        at += size
    at = 0
    for f, size in _work_layout(n, law_len, ref_cols, stateful):
        if f == name:
            return at
        at += size
    raise KeyError(name)


@intrinsic
def _view_intrinsic(typingctx, ptr, off, shape):
    """The C-contiguous float64 array of ``shape`` at ptr + off (elements): a view of the caller's buffer.

    numba's ``carray`` builds its array in a function that returns it, which
    needs reference counting; this builds the array structure in place, with
    no owner (a null meminfo), as the buffers belong to the C caller.
    """
    if not isinstance(ptr, types.CPointer) or not isinstance(off, types.Integer):
        return None
    if not isinstance(shape, types.UniTuple) or not isinstance(shape.dtype, types.Integer):
        return None
    arrty = types.Array(types.float64, shape.count, "C")

    def codegen(context, builder, sig, args):
        from numba.core import cgutils
        from numba.np.arrayobj import make_array, populate_array

        p, o, shp = args
        data = builder.gep(p, [o])
        dims = cgutils.unpack_tuple(builder, shp, shape.count)
        intp = context.get_value_type(types.intp)
        strides: list = []
        stride = intp(8)
        for d in reversed(dims):
            strides.insert(0, stride)
            stride = builder.mul(stride, builder.sext(d, intp) if d.type != intp else d)
        ary = make_array(arrty)(context, builder)
        populate_array(ary, data=data, shape=dims, strides=strides, itemsize=intp(8), meminfo=None)
        return ary._getvalue()

    return arrty(ptr, off, shape), codegen


#: The intrinsic as the kernels call it (typed Any: numba gives its call the typing context).
_view: Any = _view_intrinsic


def forward_kinematics_into(geo, consts, q, X, centres):
    """Plate pose for joint angles q by Gauss-Newton from the guess in X; writes X; 0 or the fault code 4.

    The algorithm of :func:`par4.model.kinematics.forward_kinematics` with the
    measured path's settings (``max_residual`` 0.05 m): the attachment of arm i
    shifted by -R_tp u_i lies on the sphere of radius l_B about
    c_i = P_Bi - R_tp u_i (eq 1); each Gauss-Newton step solves the normal
    equations of the n closures (one 3x3 system, by cofactors) until the
    step is below 1e-13 m; then the largest forearm length error must be
    within the residual and the plate below every elbow.
    """
    n = geo.shape[0]
    R_tp, l_A, l_B = consts[0], consts[2], consts[3]
    for i in range(n):
        ex, ey, ez, bx, by, bz = arm_vectors(geo[i, 0], geo[i, 1], l_A, math.cos(q[i]), math.sin(q[i]))
        centres[i, 0] = geo[i, 3] + ex - R_tp * geo[i, 0]
        centres[i, 1] = geo[i, 4] + ey - R_tp * geo[i, 1]
        centres[i, 2] = geo[i, 5] + ez - R_tp * geo[i, 2]
    for _ in range(FK_MAX_ITER):
        a00 = a01 = a02 = a11 = a12 = a22 = 0.0
        b0 = b1 = b2 = 0.0
        for i in range(n):
            d0 = X[0] - centres[i, 0]
            d1 = X[1] - centres[i, 1]
            d2 = X[2] - centres[i, 2]
            fi = 0.5 * ((d0 * d0 + d1 * d1 + d2 * d2) - l_B * l_B) / l_B
            r0, r1, r2 = d0 / l_B, d1 / l_B, d2 / l_B  # a row of the closures' Jacobian
            a00 += r0 * r0
            a01 += r0 * r1
            a02 += r0 * r2
            a11 += r1 * r1
            a12 += r1 * r2
            a22 += r2 * r2
            b0 -= r0 * fi
            b1 -= r1 * fi
            b2 -= r2 * fi
        s0, s1, s2 = cofactor_solve(a00, a01, a02, a01, a11, a12, a02, a12, a22, b0, b1, b2)
        X[0] += s0
        X[1] += s1
        X[2] += s2
        if max(abs(s0), abs(s1), abs(s2)) < FK_TOL:
            break
    res = 0.0
    ok = math.isfinite(X[0]) and math.isfinite(X[1]) and math.isfinite(X[2])
    for i in range(n):
        d0 = X[0] - centres[i, 0]
        d1 = X[1] - centres[i, 1]
        d2 = X[2] - centres[i, 2]
        e = abs(math.sqrt(d0 * d0 + d1 * d1 + d2 * d2) - l_B)
        if not e <= FK_MAX_RESIDUAL:  # NaN included
            ok = False
        res = max(res, e)
        if X[2] >= centres[i, 2]:
            ok = False
    return 0 if ok else 4


def init_kernel(state_p, q0_p, work_p):
    """``par4_controller_init``: :func:`init_arrays` on the caller's buffers (pointers)."""
    n = N_ARMS
    return init_arrays(
        _view(state_p, 0, (STATE_LEN,)),
        _view(q0_p, 0, (n,)),
        _view(work_p, W_X, (3,)),
        _view(work_p, W_CENTRES, (n, 3)),
    )


def init_arrays(state, q0, X, centres):
    """Initialise the state for measured angles q0: FK(q0) from the start pose, no step taken; 0 or a fault code.

    init refuses angles whose pose does not solve (a robot far from where
    the export expects it to start).  A law's state is its initial state at
    the scenario's start (``Controller.initial_state``, fixed at export), its
    carry zeros.
    """
    n = N_ARMS
    for i in range(STATE_LEN):
        state[i] = 0.0
    for i in range(n):
        if not math.isfinite(q0[i]):
            return 2
    # the first guess: the scenario's start pose, as the measured path's first guess is the plant's pose there
    for i in range(3):
        X[i] = X_START[i]
    code = forward_kinematics_into(GEO, CONSTS, q0, X, centres)
    if code != 0:
        return code
    for i in range(3):
        state[S_X_PREV + i] = X[i]
    state[S_T_PREV] = math.nan
    for i in range(LAW_LEN):
        state[S_LAW + i] = STATE0[i]
    state[S_LAW_LEN] = float(LAW_LEN)
    state[S_MAGIC] = STATE_MAGIC_VALUE
    return 0


def step_kernel(state_p, t, q_p, tau_p, work_p):
    """``par4_controller_step``: :func:`step_arrays` on the caller's buffers (pointers)."""
    n = N_ARMS
    return step_arrays(
        _view(state_p, 0, (STATE_LEN,)),
        t,
        _view(q_p, 0, (n,)),
        _view(tau_p, 0, (n,)),
        _view(work_p, W_Q, (2, n)),
        _view(work_p, W_QD, (n,)),
        _view(work_p, W_JQN, (n,)),
        _view(work_p, W_J, (n, 3)),
        _view(work_p, W_JD, (n, 3)),
        _view(work_p, W_M, (3, 3)),
        _view(work_p, W_C, (3, 3)),
        _view(work_p, W_G, (3, 3)),
        _view(work_p, W_Y, (3,)),
        _view(work_p, W_F, (3,)),
        _view(work_p, W_JDV, (n,)),
        _view(work_p, W_INFO, (2,)),
        _view(work_p, W_TAU_CMD, (n,)),
        _view(work_p, W_REF, (1, REF_COLS)),
        _view(work_p, W_X, (3,)),
        _view(work_p, W_V, (3,)),
        _view(work_p, W_CENTRES, (n, 3)),
        _view(work_p, W_QA, (n if STATEFUL else 0,)),
        _view(work_p, W_S, (LAW_LEN,)),
    )


def step_arrays(state, t, q, tau, cs, qd, jqn, J, Jd, M, C, G, y, F, jdv, info, tau_cmd, ref, X, V, centres, qa, ls):
    """One controller sample at time t for measured angles q: tau written; 0 or a fault code (tau zero).

    A fault latches: every later step returns it (zero torque) until init.
    A step that faults leaves the state as it was, the fault recorded.
    """
    n = N_ARMS
    for i in range(n):
        tau[i] = 0.0
    if state[S_MAGIC] != STATE_MAGIC_VALUE:
        return 1
    latched = int(state[S_FAULT])
    if latched != 0:
        return latched
    code = sample(state, t, q, tau, cs, qd, jqn, J, Jd, M, C, G, y, F, jdv, info, tau_cmd, ref, X, V, centres, qa, ls)
    if code != 0:
        for i in range(n):
            tau[i] = 0.0
        state[S_FAULT] = float(code)
    return code


def sample(state, t, q, tau, cs, qd, jqn, J, Jd, M, C, G, y, F, jdv, info, tau_cmd, ref, X, V, centres, qa, ls):
    """The arithmetic of one step (no latching): 0 or a fault code.

    A law with a state runs on a copy ``ls`` of it (and of the carry, in F,
    tau_cmd and tau), written back into the state only when the step succeeds.
    """
    n = N_ARMS
    if not math.isfinite(t):
        return 2
    for i in range(n):
        if not math.isfinite(q[i]):
            return 2
    k = int(state[S_SAMPLES])
    if k > 0 and not abs(t - state[S_T_PREV] - PERIOD) <= TIME_TOL * PERIOD:
        return 3
    for i in range(3):  # the guess: the last pose (the first step: the start pose, as the measured path's)
        X[i] = state[S_X_PREV + i] if k > 0 else X_START[i]
    code = forward_kinematics_into(GEO, CONSTS, q, X, centres)
    if code != 0:
        return code
    # the velocity estimate of the measured path: successive poses over the control period (the start's at k = 0)
    for i in range(3):
        V[i] = (X[i] - state[S_X_PREV + i]) / PERIOD if k > 0 else V_START[i]
    code = checked_model_terms(GEO, CONSTS, X, V, cs, qd, jdv, J, Jd, M, C, jqn, info)
    if code == 1:
        return 7 if info[0] == -1.0 else 8
    if code == 2:
        return 5
    if code == 3:
        return 6
    if code != 0:
        return 8
    # the reference at sample k; past the table's end it holds the last pose at rest
    # (a torque law's reference angles, columns 9 .. 9 + n, held too; the rates zero)
    if k < N_REF:
        for c in range(REF_COLS):
            ref[0, c] = REF[k, c]
    else:
        for c in range(REF_COLS):
            ref[0, c] = REF[N_REF - 1, c] if c < 3 or 9 <= c < 9 + n else 0.0
    if STATEFUL:  # a constant per export: numba drops the other branch before typing
        for i in range(LAW_LEN):
            ls[i] = state[S_LAW + i]
        for i in range(3):
            F[i] = state[S_CARRY + i]
        for i in range(n):
            tau_cmd[i] = state[S_CARRY + 3 + i]
            tau[i] = state[S_CARRY + 3 + n + i]
        bad = STATE_COMMAND(CONSTS, GAINS, SAT, t, PERIOD, X, V, ref, 0, J, M, C, cs, qd, qa, F, tau_cmd, tau, ls)
        if bad >= 0:
            return 12
    else:
        COMMAND(CONSTS, GAINS, SAT, t, X, V, ref, 0, J, M, C, G, y, F, tau_cmd, tau)
    for i in range(n):
        if not math.isfinite(tau[i]):
            return 9
    if STATEFUL:
        for i in range(LAW_LEN):
            state[S_LAW + i] = ls[i]
        for i in range(3):
            state[S_CARRY + i] = F[i]
        for i in range(n):
            state[S_CARRY + 3 + i] = tau_cmd[i]
            state[S_CARRY + 3 + n + i] = tau[i]
    state[S_SAMPLES] = float(k + 1)
    state[S_T_PREV] = t
    for i in range(3):
        state[S_X_PREV + i] = X[i]
        state[S_V_EST + i] = V[i]
    return 0


#: The kernel's functions, copied with the export's globals bound (par4.export.build).
KERNEL_FUNCTIONS = (forward_kinematics_into, init_arrays, sample, step_arrays, init_kernel, step_kernel)


def bindings(n: int, law_len: int = 0, ref_cols: int = 9, stateful: bool = False) -> dict:
    """The offset constants the kernels read as globals, for n arms and a law state of ``law_len`` doubles.

    ``ref_cols``: the reference table's columns; ``stateful``: the law has a
    state (its ``law_len`` doubles and the carry follow the header).
    """
    lay = (n, law_len, ref_cols, stateful)
    b: dict = {f"W_{name.upper()}": offset(name, *lay) for name, _ in _work_layout(*lay)}
    for name, _ in STATE_FIELDS:
        b[f"S_{name.upper()}"] = offset(name, n)
    b["S_HEADER"] = STATE_HEADER
    b["S_LAW"] = STATE_HEADER
    b["S_CARRY"] = STATE_HEADER + law_len
    b["STATE_LEN"] = state_length(law_len, n, stateful)
    b["LAW_LEN"] = law_len
    b["REF_COLS"] = ref_cols
    b["STATEFUL"] = bool(stateful)
    b["STATE_MAGIC_VALUE"] = STATE_MAGIC
    b["N_ARMS"] = n
    return b

"""OpenSim's Thelen 2003 muscle with its compliant tendon, natively inside MuJoCo.

The muscle is a MuJoCo ``general`` actuator on the muscle's spatial tendon with ``dyntype="user"``,
``actdim="2"`` (activation and normalised fibre length ``l_fibre / l_opt``), a zero fixed gain and
``biastype="user"``: its force is the tendon's, ``-F_T``. The dynamics and the force are C
functions (``envs/native/thelen.c``, built at install against the MuJoCo headers) installed as
MuJoCo's global ``mjcb_act_dyn`` and ``mjcb_act_bias`` callbacks, so they run inside
``mujoco.rollout``'s threads with no Python per step. The equations are OpenSim 4.6's
``Thelen2003Muscle`` (exact tendon toe constants, Gaussian active and exponential passive
force-length, Thelen's force-velocity inverse with its linear extrapolation, the fixed-width
pennation model and its minimum fibre length), except within ``FV_BLEND`` of isometric, where the
slope of Thelen's force-velocity inverse halves abruptly and two quintic-blended branches keep the
dynamics smooth for finite differences and IPOPT. Activation follows OpenSim's first-order
activation dynamics (its time constants, blended over ``tausmooth`` as MuJoCo's muscle blends them,
abrupt at 0 as in OpenSim). As in OpenSim, the rate and the force use the activation clamped to
[``MIN_ACTIVATION``, 1] but the state is not clamped below: an excitation under the minimum keeps
lowering it, and a later rise acts on the force only once it has climbed back (MuJoCo's own muscle,
the rigid model's, clamps the state instead).

Callbacks are process-global. :func:`install` sets ours once and keeps them set; they act only on
actuators tagged with :func:`tag` in ``dynprm[9]`` and pass any other user actuator to the
native callbacks installed before ours (none: zero). A Python callback already installed cannot be
chained natively, so :func:`install` refuses it with an error rather than replace it.

Fibre integration (``mode``): ``"implicit"`` (for MuJoCo's Euler and implicit integrators) takes one
step of a second-order L-stable implicit scheme (Alexander's two-stage SDIRK) of the fibre per
physics step inside the actuator, since the fibre equation is stiff (eigenvalues beyond -1e4/s at
low activation, where an explicit 1-ms step diverges); ``"continuous"`` gives the plain derivative
(for RK4 and collocation).
"""
from __future__ import annotations

import ctypes
import importlib.machinery
from functools import lru_cache
from pathlib import Path

import mujoco
import numpy as np

from envs.models import Muscle
from envs.muscle import MIN_ACTIVATION

FV_EXTRAPOLATION_THRESHOLD = 0.95
"""OpenSim's default ``fv_linear_extrap_threshold``."""
MAX_PENNATION = float(np.arccos(0.1))
"""OpenSim's default ``maximum_pennation_angle``."""
FV_BLEND = 0.01
"""Half-width, as a fraction of the isometric active force, of the smooth blend of Thelen's
concentric and eccentric force-velocity branches (``envs/native/thelen.c``; docs/decisions.md)."""
MODES = {"continuous": 0.0, "implicit": 1.0}
MODE_SLOT = 4
"""The ``dynprm`` entry that holds the mode."""
TABLE_SLOT = 5
"""The ``dynprm`` entry that holds the index of the path table's custom numeric (-1: the tendon)."""
COMPANION_SLOT = 6
"""The ``dynprm`` entry that holds the index of the muscle's companion actuator (-1: none), which
applies a two-joint tabulated muscle's torque on its second joint (``envs/native/thelen.c``)."""
N_PARAMS = mujoco.mjNDYN + mujoco.mjNGAIN + mujoco.mjNBIAS

_double_p = ctypes.POINTER(ctypes.c_double)


@lru_cache(maxsize=None)
def library() -> ctypes.CDLL:
    """The native muscle library, checked against the running MuJoCo's version."""
    here = Path(__file__).parent
    candidates = [here / f"_thelen{suffix}" for suffix in importlib.machinery.EXTENSION_SUFFIXES]
    path = next((p for p in candidates if p.exists()), None)
    if path is None:
        raise RuntimeError(f"the native Thelen muscle library is not built (looked for {candidates[0].name} in "
                           f"{here}); reinstall predkin (pip install -e .) to build it")
    lib = ctypes.CDLL(str(path))
    built, running = lib.predkin_thelen_mj_version(), mujoco.mj_version()
    if built != running:
        raise RuntimeError(f"the native Thelen muscle was built against MuJoCo {built} but MuJoCo {running} "
                           "is running; reinstall predkin to rebuild it")
    lib.predkin_thelen_tag.restype = ctypes.c_double
    lib.predkin_thelen_companion_tag.restype = ctypes.c_double
    lib.predkin_thelen_chain.argtypes = [ctypes.c_void_p, ctypes.c_void_p]
    lib.predkin_thelen_eval.argtypes = [_double_p, ctypes.c_int] + [_double_p] * 6
    lib.predkin_thelen_equilibrium.argtypes = [_double_p, ctypes.c_int] + [_double_p] * 3
    lib.predkin_thelen_table.argtypes = [_double_p, ctypes.c_int, _double_p, _double_p, _double_p]
    lib.predkin_thelen_replay.argtypes = [_double_p, ctypes.c_int, _double_p, _double_p, ctypes.c_double, _double_p]
    return lib


class _LogConfig(ctypes.Structure):
    """MuJoCo's ``mjLogConfig``."""

    _fields_ = [("logto_console", ctypes.c_ubyte), ("logto_file", ctypes.c_ubyte),
                ("logfile", ctypes.c_char * 1024), ("topics", ctypes.c_int)]


@lru_cache(maxsize=None)
def log_to_console() -> None:
    """Send MuJoCo's warnings to the console only, not also to ``MUJOCO_LOG.TXT`` in the working
    directory (MuJoCo's process-wide default), through the MuJoCo library the bindings load."""
    here = Path(mujoco.__file__).parent
    path = next((p for pattern in ("libmujoco.so*", "libmujoco*.dylib", "mujoco*.dll") for p in here.glob(pattern)), None)
    if path is None:
        raise RuntimeError(f"the MuJoCo library is not in {here}")
    lib = ctypes.CDLL(str(path))
    lib.mju_getLogConfig.restype = _LogConfig
    lib.mju_setLogConfig.argtypes = [_LogConfig]
    config = lib.mju_getLogConfig()
    config.logto_file = 0
    lib.mju_setLogConfig(config)


def tag() -> float:
    """The ``dynprm[9]`` value that marks an actuator as predkin's Thelen muscle."""
    return float(library().predkin_thelen_tag())


_installed = False


def install() -> None:
    """Set predkin's native callbacks as MuJoCo's ``mjcb_act_dyn`` and ``mjcb_act_bias`` (idempotent)."""
    global _installed
    lib = library()
    dyn, bias = lib.predkin_thelen_act_dyn, lib.predkin_thelen_act_bias
    current = (mujoco.get_mjcb_act_dyn(), mujoco.get_mjcb_act_bias())
    if _installed and current[0] is dyn and current[1] is bias:
        return
    previous = []
    for name, cb in zip(("mjcb_act_dyn", "mjcb_act_bias"), current):
        if cb is None or cb is dyn or cb is bias:
            previous.append(None)
        elif isinstance(cb, ctypes._CFuncPtr):
            previous.append(ctypes.cast(cb, ctypes.c_void_p).value)
        else:
            raise RuntimeError(f"{name} already holds a Python callback ({cb!r}); predkin's native muscle "
                               "can only chain native (ctypes) callbacks")
    lib.predkin_thelen_chain(*previous)
    mujoco.set_mjcb_act_dyn(dyn)
    mujoco.set_mjcb_act_bias(bias)
    _installed = True


def install_for(model: mujoco.MjModel) -> None:
    """:func:`install` if ``model`` has predkin's Thelen muscles: for code that receives a compiled
    model rather than building it (a model unpickled in a worker process has no callbacks yet)."""
    if model.nu and is_thelen(model).any():
        install()


def actuator_params(muscle: Muscle, tausmooth: float, mode: str = "implicit",
                    table: int = -1, companion: int = -1) -> tuple[tuple, tuple, tuple]:
    """(dynprm, gainprm, biasprm) of the MuJoCo actuator for ``muscle`` (layout: envs/native/thelen.c);
    ``table``: the index of the custom numeric that holds the muscle's (first) path table, -1 for
    none; ``companion``: the index of the actuator that applies its torque on a second joint, -1 for
    none."""
    if mode not in MODES:
        raise ValueError(f"unknown fibre integration mode {mode!r}; choose one of {sorted(MODES)}")
    dyn = [0.0] * mujoco.mjNDYN
    dyn[:4] = (muscle.activation_time_constant, muscle.deactivation_time_constant, tausmooth, MIN_ACTIVATION)
    dyn[MODE_SLOT] = MODES[mode]
    dyn[TABLE_SLOT] = float(table)
    dyn[COMPANION_SLOT] = float(companion)
    dyn[9] = tag()
    gain = [0.0] * mujoco.mjNGAIN
    gain[1:5] = (muscle.flen, FV_EXTRAPOLATION_THRESHOLD, MAX_PENNATION, FV_BLEND)
    bias = (muscle.max_isometric_force, muscle.optimal_fiber_length, muscle.tendon_slack_length,
            muscle.pennation_angle, muscle.max_contraction_velocity, muscle.fmax_tendon_strain,
            muscle.fmax_muscle_strain, muscle.kshape_active, muscle.kshape_passive, muscle.af)
    return tuple(dyn), tuple(gain), bias


def companion_params(muscle_actuator: int, table: int) -> tuple:
    """dynprm of the companion actuator of the muscle actuator ``muscle_actuator`` whose path's
    second part is the custom numeric ``table`` (its gain is zero and its bias the native one)."""
    dyn = [0.0] * mujoco.mjNDYN
    dyn[0] = float(muscle_actuator)
    dyn[TABLE_SLOT] = float(table)
    dyn[9] = float(library().predkin_thelen_companion_tag())
    return tuple(dyn)


def is_thelen(model: mujoco.MjModel) -> np.ndarray:
    """(nu,) bool: which actuators of ``model`` are predkin's Thelen muscles."""
    return ((model.actuator_dyntype == mujoco.mjtDyn.mjDYN_USER) & (model.actuator_actnum == 2)
            & (model.actuator_dynprm[:, 9] == tag()))


def model_params(model: mujoco.MjModel, actuator: int) -> np.ndarray:
    """The actuator's parameter row (dynprm, gainprm, biasprm) as the library's functions take it."""
    return np.concatenate([model.actuator_dynprm[actuator], model.actuator_gainprm[actuator],
                           model.actuator_biasprm[actuator]]).astype(float)


def _arrays(*xs):
    b = np.broadcast_arrays(*(np.asarray(x, dtype=float) for x in xs))
    return [np.ascontiguousarray(x.ravel()) for x in b], b[0].shape


def _ptr(x: np.ndarray):
    return x.ctypes.data_as(_double_p)


def _check_params(params) -> np.ndarray:
    p = np.ascontiguousarray(params, dtype=float)
    if p.shape != (N_PARAMS,):
        raise ValueError(f"Thelen parameters must be a ({N_PARAMS},) row (dynprm, gainprm, biasprm), got {p.shape}")
    return p


def fiber_state(params, activation, fiber_length, path_length) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(tendon force N, fibre rate d(l_fibre / l_opt)/dt 1/s, the rate's slope in l_fibre / l_opt)
    at the given states (broadcast)."""
    p = _check_params(params)
    (a, y, lmt), shape = _arrays(activation, fiber_length, path_length)
    force, rate, slope = np.empty_like(a), np.empty_like(a), np.empty_like(a)
    library().predkin_thelen_eval(_ptr(p), a.size, _ptr(a), _ptr(y), _ptr(lmt), _ptr(force), _ptr(rate), _ptr(slope))
    return force.reshape(shape), rate.reshape(shape), slope.reshape(shape)


def equilibrium_fiber_length(params, activation, path_length) -> np.ndarray:
    """Normalised fibre length at rest (zero fibre velocity) for each (activation, path length)."""
    p = _check_params(params)
    (a, lmt), shape = _arrays(activation, path_length)
    y = np.empty_like(a)
    library().predkin_thelen_equilibrium(_ptr(p), a.size, _ptr(a), _ptr(lmt), _ptr(y))
    return y.reshape(shape)


def replay_fiber(params, activation, path_length, timestep: float, start: float) -> np.ndarray:
    """One muscle's normalised fibre length along a prescribed motion: ``activation`` and
    ``path_length`` (K,) at times ``k * timestep``, the fibre at ``start`` at k = 0, each step the
    actuator's implicit one."""
    p = _check_params(params)
    (a, lmt), _ = _arrays(activation, path_length)
    if a.ndim != 1 or a.size < 1 or not (np.isfinite(timestep) and timestep > 0):
        raise ValueError("replay_fiber needs 1-D activation and path length series and a positive timestep")
    y = np.empty_like(a)
    y[0] = start
    library().predkin_thelen_replay(_ptr(p), a.size, _ptr(a), _ptr(lmt), float(timestep), _ptr(y))
    return y


def table_path(data, q) -> tuple[np.ndarray, np.ndarray]:
    """(path length, dl/dq) of a path table's native ``data`` (``envs.path_tables``) at ``q``."""
    table = np.ascontiguousarray(data, dtype=float)
    (x,), shape = _arrays(q)
    length, slope = np.empty_like(x), np.empty_like(x)
    library().predkin_thelen_table(_ptr(table), x.size, _ptr(x), _ptr(length), _ptr(slope))
    return length.reshape(shape), slope.reshape(shape)

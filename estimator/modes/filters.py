"""The ``ekf`` and ``ukf`` fusion modes: the 4-DOF arm filter on the session's event stream.

State: upper-arm orientation on SO(3), flexion, their rates, and (by default) the IMU heading bias,
which the camera makes observable so that vision corrects the inertial drift. Measurements: the
IMU orientation (``models.measurements.ImuOrientation``) and the camera through a swappable model,
``pixel`` (tight: the projected wrist) or ``ray_sphere`` (loose: the paper's geometry as a 3-D wrist
pseudo-measurement). Flexion limits: estimate projection after every update (the state space's
``BoxLimits`` constraint).
Camera updates are gated at the ``gate_probability`` quantile of the chi-square distribution.

A mode is the filter algorithm, the arm and a tuple of sensors (``estimator.fusion``): its settings
are presets that build the sensors (``ArmFilterMode.sensors``; the built-in sensors' own settings,
e.g. the free shoulder's, come with them: ``estimator.fusion.presets.SensorSettings``);
``imu_model="both"`` adds the raw gyroscope (with a bias block) and the accelerometer (the tilt) to
the device's orientation, ``imu_model="raw"`` uses them instead of it (no device orientation at
all); with either, imu.csv's magnetometer columns add the field's heading (``magnetometer``).
``extra_sensors`` adds any other sensor object, in every filter and smoother mode and the batch
solver.
"""

from __future__ import annotations

import abc
import math
from dataclasses import dataclass, replace
from typing import ClassVar, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from estimator.core.branches import BranchRun, BranchSettings, run_branch_filter, smoothing_history
from estimator.core.kalman import (
    EKF,
    UKF,
    Events,
    FilterResult,
    MerweScaledSigmaPoints,
    System,
    bucket_length,
    pad_events,
    run_filter,
)
from estimator.core.smoother import (
    SmootherResult,
    lag_windows,
    lagged_posteriors,
    rts_smoother,
    sample_smoothed,
)
from estimator.core.stored import stored_jit
from estimator.fusion import AbstractSensor, OrientationSensor, WristBandSensor, assemble, sensor_events
from estimator.fusion import start as fusion_start
from estimator.fusion.geometric import cut_rows
from estimator.fusion.inputs import (
    FusionInputs,
    joint_of,
    rhythm_spec,
    shoulder_rhythm_setting,
    with_shoulder_rhythm,
)
from estimator.fusion.presets import SENSOR_PARAMETERS, SensorSettings, arm_sensors
from estimator.fusion.shoulder import SHOULDERS, hold_undetermined_shoulder
from estimator.fusion.start import InitialState
from estimator.modes import FusionMode, ModeParameterError, Parameter, choose, register_mode
from estimator.modes.results import FusionResult
from models.arm import elbow_of, wrist_of
from models.camera import camera_center
from models.dynamics import ConstantRateArm
from models.geometry import ray_point_covariance
from models.inertial import Accelerometer, Gyroscope, MagnetometerHeading
from models.measurements import (
    AbstractCameraMeasurement,
    ImuOrientation,
    RaySphereWrist,
    WristPixel,
)
from models.noise import AbstractGaussian, Isotropic, NoiseAdaptation, Robust
from models.state import (
    ANGULAR_VELOCITY,
    FLEXION,
    HEADING_BIAS,
    ORIENTATION,
    SHOULDER_ACCELERATION,
    SHOULDER_POSITION,
)

__all__ = [
    "ArmFilterMode",
    "EKFMode",
    "UKFMode",
    "RTSMode",
    "FilterRun",
    "SmootherRun",
    "ARM_PARAMETERS",
    "REAL_ARM",
    "IDEAL_ARM",
    "CAMERA_MODELS",
    "arm_system",
    "session_events",
    "initial_state",
    "InitialState",
    "filter_session",
    "smooth_session",
    "posterior_samples",
    "camera_frame_result",
    "frame_posteriors",
    "frame_windows",
    "model_variance",
    "ModelError",
    "WRIST",
    "SHOULDERS",
    "IMU_MODELS",
    "branch_diagnostics",
]

IMU_MODELS = ("euler", "both", "raw")

# The defaults: the settings a real arm needs, chosen on the motion capture of the tuning subjects
# by ``python examples/tune_real_arms.py`` (which writes them to examples/params/real_arms.json; a
# test checks that the two agree) and reported on other subjects in docs/results/real-arms.md.
REAL_ARM = {
    "forearm_deviation": True,
    "noise_adaptation": True,
    "upper_arm_from_imu": True,
    "camera_heading_gain": 0.03,
    "heading_prior_deg": 0.5,
    "q_flexion": 3.0,
    "deviation_std_deg": 11.5,
    "deviation_time_constant": 10.0,
    "q_rotation": 5.0,
    "model_error_cm": 0.75,
    "model_error_lateral_cm": 0.35,
    "shoulder_rhythm": True,
}
# The ideal arm, exactly the 4-DOF model (the simulator's by default): the settings before the
# real-arm defaults, for tests of the filters' maths where the arm has no unmodelled freedom.
IDEAL_ARM = {
    "forearm_deviation": False,
    "noise_adaptation": False,
    "upper_arm_from_imu": False,
    "camera_heading_gain": 1.0,
    "heading_prior_deg": 5.0,
    "q_flexion": 10.0,
    "deviation_std_deg": math.degrees(0.2),
    "deviation_time_constant": 2.0,
    "q_rotation": 5.0,
    "model_error_cm": 0.0,
    "model_error_lateral_cm": 0.0,
    "shoulder_rhythm": False,
}
UPPER_ARM = (ORIENTATION, ANGULAR_VELOCITY)  # the blocks the IMU alone moves with upper_arm_from_imu


def real_arm_camera(camera: AbstractCameraMeasurement) -> AbstractCameraMeasurement:
    """``camera`` with the real-arm defaults' noise adaptation and gain fractions."""
    fractions = dict.fromkeys(UPPER_ARM, 0.0 if REAL_ARM["upper_arm_from_imu"] else 1.0)
    fractions[HEADING_BIAS] = REAL_ARM["camera_heading_gain"]
    adapted = replace(camera, adaptation=NoiseAdaptation(enabled=REAL_ARM["noise_adaptation"]))
    return _with_fractions(adapted, fractions)


REAL_ARM_PROCESS = ConstantRateArm(
    q_rotation=REAL_ARM["q_rotation"],
    q_flexion=REAL_ARM["q_flexion"],
    deviation_std=math.radians(REAL_ARM["deviation_std_deg"]),
    deviation_time_constant=REAL_ARM["deviation_time_constant"],
)
CAMERA_MODELS = {"pixel": WristPixel, "ray_sphere": RaySphereWrist}
WRIST = "wrist"  # the wristband sensor's name: the camera frames a result is reported at
_PLAIN = (OrientationSensor(), WristBandSensor())


def session_events(inputs: FusionInputs, mode: ArmFilterMode | None = None) -> tuple[Events, np.ndarray]:
    """The events of the sensors ``mode`` fuses on the session (without a mode: the device's
    orientation and the wristband), merged in time order (in the sensors' order at equal times).
    Returns the events and the event index of every camera frame."""
    sensors = _PLAIN if mode is None else mode.sensors(inputs)
    events, indices = sensor_events(inputs, sensors)
    return events, indices[WRIST]


def arm_system(inputs: FusionInputs, mode: ArmFilterMode) -> System:
    """The mode's arm and sensors bound to a session (:func:`estimator.fusion.assemble`): the arm
    state (flexion limits from the subject), the process model, and each sensor's state parts and
    measurement model, gated at the mode's ``gate_probability``."""
    return assemble(inputs, mode.sensors(inputs), mode.process, mode.forearm_deviation, mode.gate_probability)


def initial_state(inputs: FusionInputs, system: System, mode: ArmFilterMode, flexion=None) -> InitialState:
    """The mode's prior at the first IMU sample (:func:`estimator.fusion.start.initial_state`); the
    flexion ``flexion`` (rad) if given, else the mode's ``initial_flexion_deg``, else the geometric
    method's."""
    return fusion_start.initial_state(
        inputs, system, mode.sensors(inputs), mode.process, mode.initial_flexion_deg, flexion
    )


class FilterRun(eqx.Module):
    """A filter over one session: the bound system, the events, the result and the event index
    of each camera frame; with ``branches=2`` also the two-hypothesis run (``filtered`` is then its
    better hypothesis after each event). ``n_events``: how many of ``events`` are the session's
    (the rest pad it to its bucket length; None: all)."""

    system: System
    events: Events
    filtered: FilterResult
    camera_index: np.ndarray
    branch_run: BranchRun | None = None
    n_events: int | None = eqx.field(static=True, default=None)


class SmootherRun(eqx.Module):
    """:class:`FilterRun` followed by the RTS smoother."""

    run: FilterRun
    smoothed: SmootherResult


def _gaussian(noise):
    return noise.base if isinstance(noise, Robust) else noise


def _camera_model(name, mode):
    cls = choose("camera_model", name, CAMERA_MODELS)
    old = mode.camera
    return cls(
        noise=old.noise,
        reset_after=old.reset_after,
        adaptation=old.adaptation,
        gain_fractions=old.gain_fractions,
    )


def _rhythm(value):
    try:
        return shoulder_rhythm_setting(value)
    except ValueError as exc:
        raise ModeParameterError(str(exc)) from None


def _camera_model_name(camera):
    return next(k for k, cls in CAMERA_MODELS.items() if isinstance(camera, cls))


def _with_fractions(camera, fractions: dict):
    """``camera`` with ``fractions`` (block -> fraction of the gain) over its own; 1 is dropped."""
    held = {**dict(camera.gain_fractions), **fractions}
    return replace(camera, gain_fractions=tuple((k, v) for k, v in held.items() if v != 1.0))


def _upper_arm_from_imu(value, mode):
    return _with_fractions(mode.camera, dict.fromkeys(UPPER_ARM, 0.0 if value else 1.0))


def _camera_heading_gain(value, mode):
    value = float(value)
    if not 0.0 <= value <= 1.0:
        raise ModeParameterError(f"camera_heading_gain {value}: expected a fraction from 0 to 1")
    return _with_fractions(mode.camera, {HEADING_BIAS: value})


def _epsilon(camera):
    if not isinstance(camera, RaySphereWrist):
        raise ModeParameterError("epsilon applies to the ray_sphere camera model only")
    return camera.epsilon


# name -> where it lives in an arm mode's model objects, in the units the user gives
ARM_PARAMETERS = {
    "camera_model": Parameter("camera", None, _camera_model, _camera_model_name, "pixel or ray_sphere"),
    "imu_noise_deg": Parameter(
        "imu", lambda m: _gaussian(m.noise).sigma, lambda v, _: v * (math.pi / 180.0), math.degrees, "deg"
    ),
    "pixel_noise_px": Parameter("camera", lambda m: _gaussian(m.noise).sigma, doc="px"),
    "q_rotation": Parameter("process", lambda p: p.q_rotation, doc="rad²/s³"),
    "q_flexion": Parameter("process", lambda p: p.q_flexion, doc="rad²/s³"),
    "q_heading": Parameter("process", lambda p: p.q_heading, doc="rad²/s"),
    "flexion_rate_time_constant": Parameter("process", lambda p: p.flexion_rate_time_constant, doc="s"),
    "max_prediction_s": Parameter("process", lambda p: p.max_prediction_s, doc="s"),
    "heading_bias": Parameter("heading_bias", to_model=lambda v, _: bool(v)),
    "heading_prior_deg": Parameter("heading_prior_deg"),
    "forearm_deviation": Parameter("forearm_deviation", to_model=lambda v, _: bool(v)),
    "deviation_std_deg": Parameter(
        "process", lambda p: p.deviation_std, lambda v, _: v * (math.pi / 180.0), math.degrees, "deg"
    ),
    "deviation_time_constant": Parameter("process", lambda p: p.deviation_time_constant, doc="s"),
    "initial_flexion_deg": Parameter("initial_flexion_deg"),
    **SENSOR_PARAMETERS,  # the settings the built-in sensors bring (estimator.fusion.presets)
    "acc_noise_m_s2": Parameter("accelerometer", lambda m: m.noise.sigma, doc="m/s²"),
    "imu_model": Parameter(
        "imu_model", to_model=lambda v, _: choose("imu_model", v, {k: k for k in IMU_MODELS})
    ),
    "gyro_noise_rad_s": Parameter("gyroscope", lambda m: m.noise.sigma, doc="rad/s"),
    "magnetometer": Parameter("magnetometer", to_model=lambda v, _: bool(v), doc="use imu.csv's mag_*"),
    "mag_noise_deg": Parameter(
        "magnetometer_model",
        lambda m: m.noise.sigma,
        lambda v, _: v * (math.pi / 180.0),
        math.degrees,
        "deg (the magnetometer's heading)",
    ),
    "mag_norm_tolerance": Parameter(
        "magnetometer_model",
        lambda m: m.norm_tolerance,
        doc="of the field's norm: a sample further from the session's first ones' is refused (0: no check)",
    ),
    "mag_dip_tolerance_deg": Parameter(
        "magnetometer_model",
        lambda m: m.dip_tolerance,
        lambda v, _: v * (math.pi / 180.0),
        math.degrees,
        "deg: a sample whose dip is further from the session's first ones' is refused",
    ),
    "q_gyro_bias": Parameter("q_gyro_bias", doc="(rad/s)²/s"),
    "gate_probability": Parameter("gate_probability"),
    "noise_adaptation": Parameter(
        "camera",
        lambda m: m.adaptation,
        lambda v, mode: replace(mode.camera.adaptation, enabled=bool(v)),
        lambda a: a.enabled,
        "learn the camera noise's scale from the innovations",
    ),
    "noise_adaptation_window": Parameter("camera", lambda m: m.adaptation.window, doc="frames"),
    "noise_scale_max": Parameter("camera", lambda m: m.adaptation.scale_max, doc="of the variance"),
    "epsilon": Parameter("camera", _epsilon, doc="m (ray_sphere)"),
    "upper_arm_from_imu": Parameter(
        "camera",
        None,
        _upper_arm_from_imu,
        lambda camera: all(dict(camera.gain_fractions).get(n) == 0.0 for n in UPPER_ARM),
        "the camera never turns the upper arm: its orientation and rate are the IMU's alone",
    ),
    "camera_heading_gain": Parameter(
        "camera",
        None,
        _camera_heading_gain,
        lambda camera: dict(camera.gain_fractions).get(HEADING_BIAS, 1.0),
        "the fraction of its Kalman gain by which the camera moves the heading bias (0-1)",
    ),
    "model_error_cm": Parameter(
        "model_error_cm",
        doc="cm per axis: the arm's unmodelled motion (the fixed shoulder's, soft tissue), added to the "
        "elbow's reported uncertainty and carried to the wrist along the camera's ray",
    ),
    "model_error_lateral_cm": Parameter(
        "model_error_lateral_cm",
        doc="cm per axis: the wrist's own unmodelled displacement, added to its reported uncertainty",
    ),
    "shoulder_rhythm": Parameter(
        "shoulder_rhythm",
        to_model=lambda v, _: _rhythm(v),
        from_model=lambda v: v if isinstance(v, bool) else rhythm_spec(v),
        doc="the shoulder joint moves with the humerus: true (fitted on real arms), false, or a 3x3 "
        "matrix (m; S's x forward, y to the other shoulder, z up), or {matrix, lower, upper}",
    ),
    "branches": Parameter(
        "branches", to_model=lambda v, _: int(v), doc="1, or 2: hold both ray-sphere branches"
    ),
    "branch_prior": Parameter("branch_settings", lambda b: b.prior, doc="a second branch's starting weight"),
    "branch_separation_deg": Parameter("branch_settings", lambda b: b.min_separation_deg, doc="deg"),
    "branch_swap_margin": Parameter("branch_settings", lambda b: b.swap_margin, doc="log weight"),
}

_SIGMA_POINT_PARAMETERS = {
    "sigma_alpha": Parameter("points", lambda p: p.alpha),
    "sigma_beta": Parameter("points", lambda p: p.beta),
    "sigma_kappa": Parameter("points", lambda p: p.kappa),
}


@dataclass(frozen=True)
class ArmFilterMode(SensorSettings, FusionMode):
    """What the arm modes share: the model objects (process, IMU and camera measurement models with
    their noise objects), the filter settings and the settings the built-in sensors bring
    (:class:`~estimator.fusion.presets.SensorSettings`: the free shoulder's). Settings by name:
    :data:`ARM_PARAMETERS`."""

    probabilistic: ClassVar[bool] = True
    vectorised: ClassVar[bool] = True  # replay_many runs it as one vmapped filter (and smoother)
    smoothed: ClassVar[bool] = False  # replay_many smooths the vectorised filter's result
    online: ClassVar[bool] = False  # runs live, one event at a time (armtrack live)
    process: ConstantRateArm = REAL_ARM_PROCESS
    imu: ImuOrientation = ImuOrientation()
    camera: AbstractCameraMeasurement = real_arm_camera(WristPixel())
    heading_bias: bool = True
    heading_prior_deg: float = REAL_ARM["heading_prior_deg"]
    # the forearm may leave the sensor's flexion plane (a 5th DOF)
    forearm_deviation: bool = REAL_ARM["forearm_deviation"]
    initial_flexion_deg: float | None = None  # start flexion; None: the geometric method picks it
    # cm per axis: what the arm model leaves out (with the shoulder fixed: the shoulder girdle's
    # motion, soft tissue, tape-measured lengths), added to the joints' reported covariances
    model_error_cm: float = REAL_ARM["model_error_cm"]
    model_error_lateral_cm: float = REAL_ARM["model_error_lateral_cm"]  # the wrist's own, cm per axis
    # the shoulder joint moves with the humerus (estimator.fusion.inputs.SHOULDER_RHYTHM, models.arm):
    # True, False, or a user's own (estimator.fusion.inputs.shoulder_rhythm_setting)
    shoulder_rhythm: bool | tuple = REAL_ARM["shoulder_rhythm"]
    gate_probability: float = 0.999
    accelerometer: Accelerometer = Accelerometer(
        noise=Isotropic(0.1), acceleration_gain=0.0, acceleration_block=SHOULDER_ACCELERATION
    )
    # "both": the device's orientation and the raw gyroscope (with a bias in the state) and
    # accelerometer (moved to the shoulder joint: the tilt, and a free shoulder's acceleration)
    # "raw": the gyroscope and accelerometer instead of the device's orientation (none is used)
    imu_model: str = "euler"
    gyroscope: Gyroscope = Gyroscope()
    # with imu_model both/raw, imu.csv's mag_* columns: the field's heading in the device's
    # reference frame (z up, magnetic north +y; S through imu.reference_to_shoulder)
    magnetometer: bool = True
    magnetometer_model: MagnetometerHeading = MagnetometerHeading()
    q_gyro_bias: float = 1e-8  # (rad/s)²/s: the gyroscope bias's random walk
    # 2: hold the other ray-sphere branch as a second hypothesis where one exists (estimator.core.branches)
    branches: int = 1
    branch_settings: BranchSettings = BranchSettings()
    # sensors fused beyond the ones the settings above choose (estimator.fusion.AbstractSensor:
    # a user's own, e.g. ``replay --sensor examples/elbow_marker.py:ElbowMarker``)
    extra_sensors: tuple[AbstractSensor, ...] = ()

    def __post_init__(self):
        if not isinstance(self.camera, AbstractCameraMeasurement):
            raise ValueError(f"camera must be a camera measurement model, got {type(self.camera).__name__}")
        if not isinstance(_gaussian(self.camera.noise), AbstractGaussian):
            raise ValueError("the camera noise must be Gaussian or Robust(loss, Gaussian)")
        self.check_settings()
        if self.imu_model not in IMU_MODELS:
            raise ValueError(f"imu_model must be one of {', '.join(IMU_MODELS)}, got {self.imu_model!r}")
        if self.branches not in (1, 2):
            raise ValueError(f"branches must be 1 or 2, got {self.branches!r}")
        for sensor in self.extra_sensors:
            if not isinstance(sensor, AbstractSensor):
                raise ValueError(
                    f"extra_sensors holds {type(sensor).__name__}, not an estimator.fusion.AbstractSensor"
                )

    def arm_inputs(self, inputs: FusionInputs, origin=None) -> FusionInputs:
        """``inputs`` with this mode's shoulder: moving with the humerus where ``shoulder_rhythm``
        (:func:`estimator.fusion.inputs.with_shoulder_rhythm`, from the humerus at ``inputs``'
        first sample, or along ``origin``; every entry point applies it, once or again)."""
        return with_shoulder_rhythm(inputs, rhythm_spec(self.shoulder_rhythm), origin)

    def sensors(self, inputs: FusionInputs) -> tuple[AbstractSensor, ...]:
        """The sensors this mode fuses on a session (:func:`estimator.fusion.presets.arm_sensors`:
        the settings above as a composition, then ``extra_sensors``)."""
        return arm_sensors(self, inputs)

    def sensors_to_read(self) -> tuple[AbstractSensor, ...]:
        return self.extra_sensors

    @abc.abstractmethod
    def filter_algorithm(self):
        """The filter object (``EKF()`` or ``UKF(points)``)."""

    @abc.abstractmethod
    def estimate(self, inputs: FusionInputs) -> FusionResult:
        """The mode's own estimate of a session (filtered, smoothed or solved)."""

    def run(self, inputs: FusionInputs) -> FusionResult:
        """:meth:`estimate`, with a free shoulder held to the fixed one's estimate on the frames the
        data did not determine it (:func:`estimator.fusion.shoulder.hold_undetermined_shoulder`)."""
        inputs = self.arm_inputs(inputs)
        return hold_undetermined_shoulder(self, inputs, self.estimate(inputs))

    def diagnostics(self, res: FilterResult, cam_index) -> dict:
        """Camera update counts, the log-likelihood and the mean camera NIS of a filter run, and
        the re-initialisations: where ``camera.reset_after`` frames in a row failed the gate (the
        innovations said the state had diverged from what the camera sees), the filter re-seeded
        its state from the frame's geometric solution (:func:`estimator.core.kalman.step`).
        ``camera_reinitialized`` counts them, ``camera_reinitialized_frames`` gives the first 20
        frame indices (a replay adds their times, ``camera_reinitialized_t``).
        ``camera_mean_nis`` averages the NIS of every valid frame the model could use (outliers
        included), ``camera_mean_nis_accepted`` of the frames the gate let through. With
        ``noise_adaptation``, ``camera_noise_scale`` gives the learnt scale of the camera's noise
        variance at the last frame and its median over the frames, and ``camera_noise_px`` the
        pixel noise (standard deviation) that scale makes of ``pixel_noise_px``."""
        nis = np.asarray(res.nis)[cam_index]
        accepted = np.asarray(res.accepted)[cam_index]
        valid = accepted | np.asarray(res.rejected)[cam_index]
        resets = _reinitializations(accepted, valid, self.camera.reset_after)
        return {
            "camera_updates": int(accepted.sum()),
            "camera_rejected": int((valid & ~accepted).sum()),
            "camera_reinitialized": int(resets.size),
            "camera_reinitialized_frames": resets[:20].tolist(),
            "log_likelihood": float(res.log_likelihood),
            "camera_mean_nis": float(np.nanmean(nis[np.isfinite(nis)])) if np.isfinite(nis).any() else None,
            "camera_mean_nis_accepted": float(np.mean(nis[accepted])) if accepted.any() else None,
            **self._adaptation_diagnostics(res, cam_index),
        }

    def _adaptation_diagnostics(self, res: FilterResult, cam_index) -> dict:
        if not self.camera.adaptation.enabled or res.noise_scale is None or len(cam_index) == 0:
            return {}
        scale = np.asarray(res.noise_scale)[cam_index]
        sigma = float(_gaussian(self.camera.noise).sigma)
        last, median = float(scale[-1]), float(np.median(scale))
        return {
            "camera_noise_scale": {"last": last, "median": median},
            "camera_noise_px": {"last": sigma * math.sqrt(last), "median": sigma * math.sqrt(median)},
        }


def _reinitializations(accepted: np.ndarray, valid: np.ndarray, reset_after: int) -> np.ndarray:
    """Indices of the measurements at which the filter re-seeded from them: the rule of
    :func:`estimator.core.kalman.step` (a valid measurement after ``reset_after`` valid ones in a row
    that the gate refused) replayed on its accepted/valid flags."""
    if reset_after <= 0:
        return np.zeros(0, int)
    out, streak = [], 0
    for i in np.flatnonzero(valid):
        if streak >= reset_after:
            out.append(i)
        streak = 0 if accepted[i] else streak + 1
    return np.asarray(out, int)


def filter_session(mode: ArmFilterMode, inputs: FusionInputs, bucket: bool = True) -> FilterRun:
    """Run ``mode``'s filter over a session. With ``bucket`` the events are padded to
    :func:`estimator.core.kalman.bucket_length` with masked events (the results at the real events are
    the same), so that sessions of different lengths share one compiled filter."""
    inputs = mode.arm_inputs(inputs)
    system = arm_system(inputs, mode)
    events, cam_index = session_events(inputs, mode)
    n_events = int(events.t.shape[0])
    if bucket:
        events = pad_events(events, bucket_length(n_events))
    start = initial_state(inputs, system, mode)
    x0, P0, t0 = start.mean, start.covariance, start.time
    if mode.branches == 2:
        br = run_branch_filter(
            mode.filter_algorithm(), system, events, x0, P0, t0, system.kind(WRIST), mode.branch_settings
        )
        return FilterRun(system, events, br.filtered, cam_index, br, n_events)
    filtered = run_filter(mode.filter_algorithm(), system, events, x0, P0, t0)
    return FilterRun(system, events, filtered, cam_index, None, n_events)


def smooth_session(mode: ArmFilterMode, inputs: FusionInputs, bucket: bool = True) -> SmootherRun:
    """``mode``'s filter followed by the RTS smoother of the same filter object (``bucket``: see
    :func:`filter_session`; a masked event after the last real one leaves the smoothed states
    unchanged)."""
    run = filter_session(mode, inputs, bucket)
    # two branches: the final better hypothesis's own history, back to where it started
    history = run.filtered if run.branch_run is None else smoothing_history(run.branch_run)
    return SmootherRun(run, rts_smoother(mode.filter_algorithm(), run.system, run.events, history))


def posterior_samples(mode: ArmFilterMode, inputs: FusionInputs, n: int = 100, seed: int = 0):
    """``n`` draws of the elbow and wrist trajectories (m, S) at the camera frame times from the
    RTS smoother's posterior of ``mode``'s filter (:func:`estimator.core.smoother.sample_smoothed`):
    arrays ``(n, frames, 3)``. What the clinical measures' intervals are computed from."""
    if not isinstance(mode, ArmFilterMode):
        raise TypeError(f"posterior samples need a filter mode (ekf, ukf, rts), not {mode.name!r}")
    inputs = mode.arm_inputs(inputs)
    r = smooth_session(mode, inputs)
    states = sample_smoothed(r.run.system.space, r.smoothed, jax.random.PRNGKey(seed), int(n))
    idx = jnp.asarray(r.run.camera_index)
    states = jax.tree_util.tree_map(lambda a: a[:, idx], states)
    elbow, wrist = _sampled_joints(states, inputs.geometry)
    return np.asarray(elbow), np.asarray(wrist)


@stored_jit(semantics="jit")
def _sampled_joints(states, geometry):
    """Elbow and wrist of states stacked ``(draws, frames, ...)``; compiled once per shape."""
    one = lambda x: (elbow_of(x, geometry), wrist_of(x, geometry))  # noqa: E731
    return jax.vmap(jax.vmap(one))(states)


def frame_posteriors(filt, system: System, t, filtered: FilterResult, cam_index, n_events=None, swapped=None):
    """A causal filter's posterior at each camera frame given the events up to the first one after
    the frame's time (the IMU sample after it: ``geometric`` interpolates the IMU's orientation to a
    frame from the samples either side, and a live run waits for that sample before it fuses the
    frame, so it costs no latency): one short RTS step back from it
    (:func:`estimator.core.smoother.lagged_posteriors`). Without it the upper arm at a frame is
    the last sample's carried on at its estimated rate, and the elbow was worse than the IMU alone
    on 8 of the 44 UE-ADL trials (by up to 0.05 cm); with it on none. ``t``: the events' times
    (padded as the filtered rows are), ``n_events``: how many are real; ``swapped`` (two branches,
    per event): the filtered row went over to the other hypothesis there, and a frame whose window
    holds such an event keeps its filtered posterior. Returns the means (one row per frame),
    covariances and the rows' index for :func:`camera_frame_result`."""
    if not len(cam_index):
        return filtered.filtered_means, filtered.filtered_covariances, cam_index
    windows, steps = frame_windows(np.asarray(t), cam_index, n_events, swapped)
    means, covs = lagged_posteriors(
        filt,
        system,
        filtered.filtered_means,
        filtered.filtered_covariances,
        t,
        jax.device_put(windows),
        jax.device_put(steps),
    )
    return means, covs, np.arange(len(cam_index))


def frame_windows(t, cam_index, n_events=None, swapped=None):
    """:func:`frame_posteriors`' windows and steps (on the host), the frames padded to
    :func:`estimator.core.kalman.bucket_length` rows (the last repeated)."""
    m = len(cam_index)
    if not m:  # no frame: windows of the first event alone, one per padded row
        return np.zeros((bucket_length(0), 2), np.int32), np.zeros(bucket_length(0), np.int32)
    windows, steps = lag_windows(t, cam_index, n_events)
    if swapped is not None:
        swaps = np.concatenate([[0], np.cumsum(np.asarray(swapped, np.int64))])
        first = np.asarray(cam_index) + 1
        steps = np.where(swaps[first + steps] > swaps[first], 0, steps).astype(np.int32)
    pad = bucket_length(m) - m  # a few frame counts: programs are shared
    windows = np.concatenate([windows, np.repeat(windows[-1:], pad, 0)])
    steps = np.concatenate([steps, np.repeat(steps[-1:], pad)])
    return windows, steps


def _filtered_result(mode: ArmFilterMode, inputs: FusionInputs) -> FusionResult:
    """A causal filter mode's result: the filtered posterior at the camera frames, each given the
    IMU sample after it (:func:`frame_posteriors`; with two branches the leader's)."""
    inputs = mode.arm_inputs(inputs)
    r = filter_session(mode, inputs)
    f = r.filtered
    diag = {**mode.diagnostics(f, r.camera_index), **branch_diagnostics(r)}
    swapped = None if r.branch_run is None else r.branch_run.swapped
    means, covs, index = frame_posteriors(
        mode.filter_algorithm(), r.system, r.events.t, f, r.camera_index, r.n_events, swapped
    )
    return camera_frame_result(inputs, r.system, means, covs, index, diag, model_variance(mode, r.system))


def branch_diagnostics(run: FilterRun) -> dict:
    """With two branches: the camera frames at which both were held, the hypotheses started, and
    the switches (the better one changed: the estimate went over to the other branch). Empty for
    one branch."""
    br = run.branch_run
    if br is None:
        return {}
    idx = np.asarray(run.camera_index)
    active, swapped = np.asarray(br.active), np.asarray(br.swapped)
    return {
        "branch_frames_two": int(active[idx].sum()),
        "branch_started": int(np.asarray(br.started).sum()),
        "branch_switches": int(swapped.sum()),
    }


@stored_jit(semantics="jit")
def _positions_and_covariances(space, geometry, means, covs, idx, model_error, camera_centre):
    """The joints and their covariances at the events ``idx``, and the means there (one program:
    the gathers too). ``model_error`` (:class:`ModelError`, :func:`model_variance`), the model error
    that no state holds, is added: to the elbow's covariance its variance per axis; to the wrist's
    that variance carried along the ray from ``camera_centre`` (m, S) through the wrist
    (:func:`models.geometry.ray_point_covariance`: the camera holds the wrist across its ray, and the
    elbow's error moves it along the ray), and the wrist's own variance per axis."""
    means = jax.tree_util.tree_map(lambda a: a[idx], means)

    def one(x, P):
        zero = jnp.zeros(space.dim, P.dtype)
        Je = jax.jacfwd(lambda d: elbow_of(space.boxplus(x, d), geometry))(zero)
        Jw = jax.jacfwd(lambda d: wrist_of(space.boxplus(x, d), geometry))(zero)
        elbow, wrist = elbow_of(x, geometry), wrist_of(x, geometry)
        sphere = jnp.asarray(model_error.elbow, P.dtype)
        Ce = Je @ P @ Je.T + sphere * jnp.eye(3, dtype=P.dtype)
        Cw = Jw @ P @ Jw.T + ray_point_covariance(wrist, elbow, camera_centre, sphere, model_error.wrist)
        Ce, Cw = 0.5 * (Ce + Ce.T), 0.5 * (Cw + Cw.T)  # symmetric to the last bit (float32: 5e-5)
        return (elbow, wrist, Ce, Cw, jnp.sqrt(jnp.trace(Ce)), jnp.sqrt(jnp.trace(Cw)))

    return jax.vmap(one)(means, covs[idx]), means


class ModelError(NamedTuple):
    """The model error that a mode adds to its joints' reported covariances (m², per axis): the
    elbow's (the arm's unmodelled motion, carried to the wrist along the camera's ray) and the
    wrist's own."""

    elbow: float = 0.0
    wrist: float = 0.0


def model_variance(mode, system: System) -> ModelError:
    """What a mode adds to its joints' reported covariances (:class:`ModelError`): its
    ``model_error_cm`` and ``model_error_lateral_cm`` squared where the shoulder is fixed (the arm's
    unmodelled motion: the shoulder girdle's 1-3 cm, soft tissue, lengths off by a tape measure's
    error), none with a free shoulder, whose state holds the shoulder's motion."""
    if SHOULDER_POSITION in system.space:
        return ModelError()
    cm2 = lambda v: (0.01 * float(v)) ** 2  # noqa: E731
    return ModelError(cm2(mode.model_error_cm), cm2(mode.model_error_lateral_cm))


def camera_frame_result(
    inputs: FusionInputs, system: System, means, covs, cam_index, diagnostics, model_variance=None
) -> FusionResult:
    """A posterior (filtered or smoothed, one row per event) at the camera frame times, the joints'
    covariances with ``model_variance`` (:class:`ModelError`, :func:`model_variance`) added. The frames
    are padded to :func:`estimator.core.kalman.bucket_length` for the compiled joint positions (one
    program serves sessions of different lengths) and cut back."""
    m = len(cam_index)
    idx = np.asarray(cam_index)
    if m:
        idx = np.concatenate([idx, np.full(bucket_length(m) - m, idx[-1])])
    joints, means = _positions_and_covariances(
        system.space,
        inputs.geometry,
        means,
        covs,
        jax.device_put(idx),
        model_variance or ModelError(),
        camera_center(inputs.camera),
    )
    elbow, wrist, elbow_cov, wrist_cov, elbow_std, wrist_std = cut_rows(joints, m)
    means = cut_rows(means, m)
    shoulder_cov, shoulder = None, None
    if SHOULDER_POSITION in system.space:
        i = system.space.index(SHOULDER_POSITION)
        shoulder_cov = np.asarray(covs)[np.asarray(cam_index)][:, i, i]  # on the host: no gather to compile
        shoulder = jax.device_put(joint_of(inputs.geometry, elbow, means[ORIENTATION]))
    return FusionResult(
        inputs.cam_t,
        elbow,
        wrist,
        means[ORIENTATION],
        means[FLEXION],
        elbow_std,
        wrist_std,
        elbow_cov,
        wrist_cov,
        diagnostics,
        shoulder,
        shoulder_cov,
    )


@register_mode
@dataclass(frozen=True)
class EKFMode(ArmFilterMode):
    """Error-state EKF on the 4-DOF arm (Jacobians by JAX)."""

    name: ClassVar[str] = "ekf"
    online: ClassVar[bool] = True
    PARAMETERS: ClassVar = ARM_PARAMETERS

    def filter_algorithm(self):
        return EKF()

    def estimate(self, inputs: FusionInputs) -> FusionResult:
        return _filtered_result(self, inputs)


@register_mode
@dataclass(frozen=True)
class UKFMode(ArmFilterMode):
    """Unscented filter on the same models (Merwe scaled sigma points)."""

    name: ClassVar[str] = "ukf"
    online: ClassVar[bool] = True
    PARAMETERS: ClassVar = {**ARM_PARAMETERS, **_SIGMA_POINT_PARAMETERS}
    points: MerweScaledSigmaPoints = MerweScaledSigmaPoints()

    def filter_algorithm(self):
        return UKF(self.points)

    def estimate(self, inputs: FusionInputs) -> FusionResult:
        return _filtered_result(self, inputs)


@register_mode
@dataclass(frozen=True)
class RTSMode(ArmFilterMode):
    """The filter followed by a Rauch-Tung-Striebel smoother (offline): extended by default,
    unscented with ``unscented=True``."""

    name: ClassVar[str] = "rts"
    smoothed: ClassVar[bool] = True
    PARAMETERS: ClassVar = {
        **ARM_PARAMETERS,
        "unscented": Parameter("unscented", to_model=lambda v, _: bool(v)),
        **_SIGMA_POINT_PARAMETERS,
    }
    unscented: bool = False
    points: MerweScaledSigmaPoints = MerweScaledSigmaPoints()

    def filter_algorithm(self):
        return UKF(self.points) if self.unscented else EKF()

    def estimate(self, inputs: FusionInputs) -> FusionResult:
        inputs = self.arm_inputs(inputs)
        r = smooth_session(self, inputs)
        sm, f = r.smoothed, r.run
        diag = {**self.diagnostics(f.filtered, f.camera_index), **branch_diagnostics(f)}
        return camera_frame_result(
            inputs,
            f.system,
            sm.smoothed_means,
            sm.smoothed_covariances,
            f.camera_index,
            diag,
            model_variance(self, f.system),
        )

"""Stored programs (estimator.core.stored): what goes into a key, the settings it must see, and
programs loaded from disk giving the estimates of a fresh compilation."""

import hashlib
import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from estimator import get_mode, prepare
from estimator.core import stored
from estimator.errors import ModeParameterError
from estimator.fusion.shoulder import SHOULDERS
from estimator.modes.filters import IMU_MODELS
from sensors.simulate import simulate


class Model(eqx.Module):
    gain: jax.Array
    scale: float = eqx.field(static=True)
    name: str = eqx.field(static=True, default="a")


@stored.stored_jit
def _affine(model, x):
    return model.gain * x * model.scale


@stored.stored_jit(semantics="jit")
def _double(x, y):
    return 2.0 * x + y


@pytest.fixture(autouse=True, scope="module")
def _without_jax_cache():
    """These tests count the programs compiled and stored; the suite's shared JAX compilation
    cache (tests/conftest.py) stays out of them (its hits, another worker's entries)."""
    from jax.experimental.compilation_cache import compilation_cache

    was = jax.config.jax_enable_compilation_cache
    compilation_cache.reset_cache()
    jax.config.update("jax_enable_compilation_cache", False)
    yield
    jax.config.update("jax_enable_compilation_cache", was)
    compilation_cache.reset_cache()


@pytest.fixture
def folder(tmp_path):
    stored.use_folder(tmp_path / "programs")
    yield tmp_path / "programs"
    stored.use_folder(None)
    stored.forget()


def _key(*args, semantics="filter", name="f"):
    leaves, treedef = jax.tree_util.tree_flatten((args, {}))
    is_dynamic = stored._is_dynamic(semantics)
    return stored.program_key(name, leaves, treedef, [bool(is_dynamic(x)) for x in leaves])


def test_the_key_sees_every_static_value_shape_dtype_and_structure_but_not_array_values():
    x = jnp.ones(3)
    base = _key(Model(jnp.float64(2.0), 1.5), x)
    assert base == _key(Model(jnp.float64(7.0), 1.5), x + 4.0)  # other values, one program
    assert base == _key(Model(np.float64(2.0), 1.5), np.ones(3))  # NumPy's arrays: the default device's
    assert base != _key(Model(jnp.float64(2.0), 1.5), x, name="g")  # another function
    others = [
        _key(Model(jnp.float64(2.0), 1.25), x),  # a static field
        _key(Model(jnp.float64(2.0), 1.5, "b"), x),  # a static string
        _key(Model(jnp.float64(2.0), 1.5), jnp.ones(4)),  # a shape
        _key(Model(jnp.float64(2.0), 1.5), jnp.ones(3, jnp.float32)),  # a dtype
        _key(Model(jnp.float64(2.0), 1.5), jnp.asarray(1.0)),  # weakly typed
        _key(Model(jnp.float64(2.0), 1.5), jnp.asarray(1.0, jnp.float64)),
        _key(Model(jnp.float64(2.0), 1.5), (x,)),  # the tree's structure
        _key(Model(jnp.float64(2.0), 1.5), x, 0.5),  # a Python float: static under filter_jit
        _key(Model(jnp.float64(2.0), 1.5), x, 0.25),
    ]
    assert len({base, *others}) == len(others) + 1
    # a static array (equinox warns, a user may still do it) is written out exactly: numpy's
    # printing would show these alike (8 digits; the first and last three of 2,000)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        close = [_key(Model(jnp.float64(2.0), np.array([v])), x) for v in (0.1, 0.1 + 1e-12)]
        long = [np.zeros(2000), np.zeros(2000)]
        long[1][1000] = 1.0
        arrays = [_key(Model(jnp.float64(2.0), a), x) for a in long]
    assert close[0] != close[1] and arrays[0] != arrays[1]
    # under jax.jit's semantics a Python float is traced: its value is not in the key, its kind is
    assert _key(x, 0.5, semantics="jit") == _key(x, 0.25, semantics="jit")
    assert _key(x, 0.5, semantics="jit") != _key(x, 1, semantics="jit")


def test_the_key_sees_versions_source_device_flags_and_jax_settings(monkeypatch):
    x = jnp.ones(3)
    base = _key(x)
    monkeypatch.setattr(stored, "_source_digest", lambda: "another source")
    assert _key(x) != base
    monkeypatch.undo()
    monkeypatch.setattr(stored, "_fixed_environment", lambda: "jax=0.0|cpu|another device")
    assert _key(x) != base
    monkeypatch.undo()
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_enable_fast_math=true")
    assert _key(x) != base
    monkeypatch.undo()
    assert _key(x) == base
    with jax.default_matmul_precision("highest"):  # a JAX setting that changes programs
        assert _key(x) != base
    with jax.log_compiles(True):  # one that does not
        assert _key(x) == base
    with jax.enable_x64(False):  # the same call in float32 is another program
        assert _key(x) != base


def test_a_call_is_compiled_once_stored_and_loaded_with_the_same_result(folder):
    model = Model(jnp.asarray([1.0, 2.0]), 3.0)
    before = dict(stored.STATS)
    first = _affine(model, jnp.asarray([0.5, 0.25]))
    assert stored.STATS["compiled"] == before["compiled"] + 1
    assert stored.usage(folder)[0] == 1
    stored.forget()  # as a new process: from the file
    again = _affine(model, jnp.asarray([0.5, 0.25]))
    assert stored.STATS["loaded"] == before["loaded"] + 1
    np.testing.assert_array_equal(np.asarray(first), [1.5, 1.5])
    np.testing.assert_array_equal(np.asarray(again), np.asarray(first))
    # another static value: another program, its own file
    np.testing.assert_allclose(np.asarray(_affine(Model(model.gain, 2.0), jnp.ones(2))), [2.0, 4.0])
    assert stored.usage(folder)[0] == 2
    # jax.jit semantics: the Python float is an input, not a new program
    assert float(_double(jnp.asarray(1.0), 0.5)) == 2.5 and float(_double(jnp.asarray(1.0), 3.0)) == 5.0
    assert stored.usage(folder)[0] == 3
    assert stored.clear(folder) > 0 and stored.usage(folder) == (0, 0)


def test_a_torn_file_is_compiled_again_and_replaced(folder):
    x = jnp.asarray([1.0, 2.0])
    _double(x, 1.0)
    (file,) = list(folder.iterdir())
    file.write_bytes(file.read_bytes()[:100])
    stored.forget()
    compiled = stored.STATS["compiled"]
    np.testing.assert_array_equal(np.asarray(_double(x, 1.0)), [3.0, 5.0])
    assert stored.STATS["compiled"] == compiled + 1 and file.stat().st_size > 100


def test_functions_in_the_arguments_and_traced_calls_run_through_jit(folder):
    @stored.stored_jit
    def apply(f, x):
        return f(x)

    unstorable, traced = stored.STATS["unstorable"], stored.STATS["traced"]
    assert float(apply(jnp.sin, jnp.asarray(0.0))) == 0.0  # jnp.sin prints with its address
    assert float(apply(lambda v: v + 1.0, jnp.asarray(1.0))) == 2.0
    assert stored.STATS["unstorable"] == unstorable + 2 and stored.usage(folder)[0] == 0
    out = jax.vmap(lambda v: _double(v, 1.0))(jnp.arange(3.0))
    np.testing.assert_array_equal(np.asarray(out), [1.0, 3.0, 5.0])
    assert stored.STATS["traced"] == traced + 1 and stored.usage(folder)[0] == 0


def test_the_folder_keeps_its_size_limit_least_recently_used_first(tmp_path):
    stored.use_folder(tmp_path, max_bytes=1)
    try:
        _double(jnp.ones(2), 1.0)
        _double(jnp.ones(3), 1.0)
        assert stored.usage(tmp_path)[0] <= 1  # each new program pushes the older out
    finally:
        stored.use_folder(None)
        stored.forget()


# --- every setting of the filter modes reaches a stored program's key or inputs ---------------------

_CHOICES = {"camera_model": ("pixel", "ray_sphere"), "imu_model": IMU_MODELS, "shoulder": SHOULDERS}
_FRACTIONS = {"gate_probability", "camera_heading_gain", "branch_prior", "shoulder_determined"}
# settings that act only where another setting turns their part on
_CONTEXT = {
    "epsilon": {"camera_model": "ray_sphere"},
    "shoulder_std_m": {"shoulder": "free"},
    "shoulder_hold_s": {"shoulder": "free"},
    "shoulder_depth_std_m": {"shoulder": "free"},
    "shoulder_pixel_noise_px": {"shoulder": "free"},
    "shoulder_acc_bias_std": {"shoulder": "free"},
    "shoulder_acc_bias_q": {"shoulder": "free"},
    "shoulder_from_wrist": {"shoulder": "free"},
    "shoulder_determined": {"shoulder": "free"},
    "acc_noise_m_s2": {"imu_model": "both"},
    "gyro_noise_rad_s": {"imu_model": "both"},
    "magnetometer": {"imu_model": "both"},
    "mag_noise_deg": {"imu_model": "both"},
    "mag_norm_tolerance": {"imu_model": "both"},
    "mag_dip_tolerance_deg": {"imu_model": "both"},
    "q_gyro_bias": {"imu_model": "both"},
    "branch_prior": {"branches": 2},
    "branch_separation_deg": {"branches": 2},
    "branch_swap_margin": {"branches": 2},
}


# settings that act on the programs' results on the host, not inside a program (the do-no-harm choice
# of which frames keep the free shoulder's estimate: tests/estimator/fusion/test_shoulder_do_no_harm.py)
_AFTER_PROGRAMS = {"shoulder_determined"}


def _other(name, value):
    """Another valid value of a setting."""
    if name in _CHOICES:
        return next(c for c in _CHOICES[name] if c != value)
    if isinstance(value, bool):
        return not value
    if name == "branches":
        return 2 if value == 1 else 1
    if value is None:
        return 40.0
    if name in _FRACTIONS:
        return 0.5 if value != 0.5 else 0.25
    if isinstance(value, (int, float)):
        return value * 1.25 + 0.01
    raise AssertionError(f"test_stored: give the setting {name} ({value!r}) another value")


class _Changed(Exception):
    pass


@pytest.fixture(scope="module")
def short_inputs():
    sim = simulate(
        seconds=2.0,
        seed=5,
        video=False,
        exercise="reach",
        raw_imu=True,
        magnetometer=True,
        shoulder_target=True,
    )
    return prepare(sim.session)


def _calls_of(mode, inputs, baseline=None, monkeypatch=None):
    """The stored programs a fusion calls: (function, key, digest of the array inputs) in call
    order. With ``baseline``, stops at the first call that differs from it (``_Changed``) and
    answers a filter call the same as the baseline's with the baseline's result (no compilation)."""
    calls, outputs = [], {}
    original = stored._Stored.__call__

    def spy(self, *args, **kwargs):
        leaves, treedef = jax.tree_util.tree_flatten((args, kwargs))
        is_dynamic = stored._is_dynamic(self._semantics)
        dynamic = [bool(is_dynamic(x)) for x in leaves]
        key = stored.program_key(self._name, leaves, treedef, dynamic)
        digest = hashlib.sha256()
        for x, d in zip(leaves, dynamic, strict=True):
            if d:
                digest.update(np.ascontiguousarray(np.asarray(x)).tobytes())
        call = (self._fn.__name__, key, digest.hexdigest())
        if baseline is not None:
            if len(calls) >= len(baseline[0]) or baseline[0][len(calls)] != call:
                raise _Changed(call)
            if len(calls) in baseline[1]:
                calls.append(call)
                return baseline[1][len(calls) - 1]
        calls.append(call)
        out = original(self, *args, **kwargs)
        if self._fn.__name__ in ("run_filter", "run_branch_filter", "rts_smoother"):
            outputs[len(calls) - 1] = out
        return out

    monkeypatch.setattr(stored._Stored, "__call__", spy)
    try:
        result = mode.run(inputs)
    finally:
        monkeypatch.undo()
    return calls, outputs, result


@pytest.mark.parametrize("name", ["ekf", "ukf"])
def test_every_setting_of_a_filter_mode_changes_a_stored_programs_key_or_inputs(
    name, short_inputs, folder, monkeypatch
):
    """A stored program is reused only for the same key and arrays, so a setting that reached
    neither would replay a stale program. Each setting of the mode, changed in turn (in the context
    that turns its part on), changes the key or the array inputs of a program the replay calls."""
    base_mode = get_mode(name)
    contexts = {}
    for setting in type(base_mode).PARAMETERS:
        context = tuple(sorted(_CONTEXT.get(setting, {}).items()))
        contexts.setdefault(context, []).append(setting)
    assert set(_CONTEXT) <= set(type(base_mode).PARAMETERS)  # the table names real settings
    unseen = []
    for context, settings in contexts.items():
        mode = base_mode.with_params(**dict(context))
        baseline = _calls_of(mode, short_inputs, monkeypatch=monkeypatch)[:2]
        assert [c for c in baseline[0] if c[0] in ("run_filter", "run_branch_filter")], baseline[0]
        for setting in settings:
            if setting in _AFTER_PROGRAMS:
                continue
            value = mode.parameter_values()[setting]
            try:
                changed = mode.with_params(**{setting: _other(setting, value)})
            except ModeParameterError as exc:
                raise AssertionError(f"{setting}: {exc}") from None
            try:
                _calls_of(changed, short_inputs, baseline, monkeypatch)
            except _Changed:
                continue
            unseen.append((setting, dict(context)))
    assert unseen == [], unseen


@pytest.mark.parametrize(
    ("name", "dtype", "tol"), [("ekf", "float64", 1e-9), ("rts", "float64", 1e-9), ("ekf", "float32", 1e-5)]
)
def test_programs_loaded_from_disk_give_the_estimates_of_a_fresh_compilation(name, dtype, tol, folder):
    """Loaded programs (as a later process loads them) against ordinary ``jit``: the same elbow and
    wrist within ``tol`` m, the same covariances."""
    sim = simulate(seconds=2.0, seed=6, video=False, exercise="mixed")
    inputs = prepare(sim.session, dtype=jnp.dtype(dtype))
    mode = get_mode(name)
    stored.use_folder(None)
    fresh = mode.run(inputs)
    stored.use_folder(folder)
    mode.run(inputs)  # compiled and stored
    stored.forget()
    loaded, compiled = stored.STATS["loaded"], stored.STATS["compiled"]
    again = mode.run(inputs)
    assert stored.STATS["compiled"] == compiled  # nothing compiled ...
    assert stored.STATS["loaded"] - loaded == stored.usage(folder)[0] >= 4  # ... every program loaded
    assert again.wrist.dtype == jnp.dtype(dtype)
    for field in ("elbow", "wrist", "wrist_cov"):
        a, b = np.asarray(getattr(fresh, field)), np.asarray(getattr(again, field))
        np.testing.assert_array_equal(np.isnan(a), np.isnan(b))
        assert np.nanmax(np.abs(a - b)) <= tol, field

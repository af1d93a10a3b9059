"""estimator.fusion: sensors as parts, the system assembled from them, a user's sensor from a file."""

import dataclasses
import re

import jax.numpy as jnp
import numpy as np
import pytest

from estimator.app.cli import main
from estimator.fusion import (
    AbstractSensor,
    AbstractStatePart,
    GyroBias,
    MissingStreamError,
    WristBandSensor,
    assemble,
    load_sensor,
)
from estimator.fusion.inputs import prepare
from estimator.fusion.loading import SensorLoadError
from estimator.fusion.presets import arm_sensors
from estimator.modes import get_mode
from estimator.modes.filters import WRIST, arm_system, session_events
from models.camera import project
from models.dynamics import ConstantRateArm, RandomWalk
from models.state import VectorBlock
from sensors.session import BadRowError, read_session
from tests.paths import ROOT

MARKER = f"{ROOT / 'examples' / 'elbow_marker.py'}:ElbowMarker"


@pytest.fixture(scope="module")
def marked(tmp_path_factory):
    """A simulated session with the elbow marker's columns, written by the command line."""
    folder = tmp_path_factory.mktemp("fusion") / "s"
    argv = ["simulate", str(folder), "--seconds", "3", "--no-video", "--seed", "5", "--raw-imu"]
    assert main(argv + ["--magnetometer", "--shoulder-target", "--sensor", MARKER]) == 0
    return folder


@pytest.mark.slow
def test_simulate_emits_the_sensors_column_from_the_truth(marked):
    """The synthesised column is the projected true elbow plus the sensor's 2 px noise."""
    session = read_session(marked)
    cam = session.camera
    assert cam.columns[-2:] == ["elbow_u", "elbow_v"]
    uv = cam.numbers("elbow_u", "elbow_v")
    t = np.asarray(cam["t"])
    elbow = np.stack([np.interp(t, session.truth["t"], session.truth[f"elbow_{a}"]) for a in "xyz"], -1)
    err = uv - np.asarray(project(session.camera_model, jnp.asarray(elbow)))
    assert np.all(np.abs(err.mean(axis=0)) < 0.4) and np.all(np.abs(err.std(axis=0) - 2.0) < 0.3), err.std(0)
    assert {"shoulder_u", "u", "v"} <= set(cam.columns)  # the other columns are kept


def test_a_sensors_stream_is_keyed_by_name_and_its_model_joins_the_system(marked):
    sensor = load_sensor(MARKER)
    session = read_session(marked)
    inputs = prepare(session, sensors=(sensor,))
    assert set(inputs.streams) == {
        "accelerometer",
        "gyroscope",
        "magnetometer",
        "shoulder_target",
        "elbow_marker",
    }
    stream = inputs.streams["elbow_marker"]
    np.testing.assert_allclose(np.asarray(stream.t), np.asarray(inputs.cam_t))
    np.testing.assert_allclose(np.asarray(stream.z), session.camera.numbers("elbow_u", "elbow_v"), rtol=1e-6)
    mode = dataclasses.replace(get_mode("ekf"), extra_sensors=(sensor,))
    system = arm_system(inputs, mode)
    assert system.names == ("orientation", "wrist", "elbow_marker")
    assert system.measurements[system.kind("elbow_marker")].camera is not None  # bound to the session
    events, cam_index = session_events(inputs, mode)
    kinds = np.asarray(events.kind)
    assert (kinds == system.kind("elbow_marker")).sum() == len(session.camera)
    assert np.all(kinds[cam_index] == system.kind(WRIST))
    # at one frame's time the wrist comes before the marker: the sensors' order
    k = np.flatnonzero(kinds == system.kind("elbow_marker"))[0]
    assert kinds[k - 1] == system.kind(WRIST) and np.asarray(events.t)[k - 1] == np.asarray(events.t)[k]


def test_the_flags_build_their_sensor_compositions(marked):
    inputs = prepare(read_session(marked))
    names = lambda **p: tuple(s.name for s in arm_sensors(get_mode("ekf", **p), inputs))  # noqa: E731
    assert names() == ("orientation", "wrist")
    assert names(shoulder="free") == ("orientation", "wrist", "accelerometer", "shoulder_target")
    assert names(imu_model="both") == ("orientation", "wrist", "accelerometer", "gyroscope", "magnetometer")
    assert names(imu_model="raw", magnetometer=False) == ("wrist", "accelerometer", "gyroscope")
    # the heading bias is the orientation sensor's part: off, the state has no such block
    assert "heading_bias" in arm_system(inputs, get_mode("ekf")).space
    assert "heading_bias" not in arm_system(inputs, get_mode("ekf", heading_bias=False)).space
    # the free shoulder's motion is one part, held once, though two sensors need it
    free = arm_system(inputs, get_mode("ekf", shoulder="free")).space
    fixed = arm_system(inputs, get_mode("ekf")).space  # 10: the forearm's deviation by default
    # (+3: the accelerometer's slow error at the joint, its bias part)
    assert free.names.count("shoulder_position") == 1 and free.dim == fixed.dim + 9 + 3 == 10 + 12
    assert free.names[-1] == "shoulder_acceleration_bias"


class _Bias(AbstractStatePart):
    name = "marker_bias"
    q: float = 1e-4

    def blocks(self):
        return (VectorBlock("marker_bias", 2),)

    def process(self, inputs):
        return RandomWalk("marker_bias", q=self.q)

    def prior_sigma(self, inputs):
        return {"marker_bias": 3.0}


class _Biased(WristBandSensor):
    name = "biased_band"
    bias: _Bias = _Bias()

    def state_parts(self):
        return (self.bias,)


def test_assembly_holds_each_part_once_and_refuses_conflicts(marked):
    inputs = prepare(read_session(marked))
    arm = ConstantRateArm()
    system = assemble(inputs, (WristBandSensor(), _Biased()), arm)
    assert system.space.names[-1] == "marker_bias" and system.space.dim == 8 + 2
    assert system.process.parts[0] is arm and isinstance(system.process.parts[1], RandomWalk)

    class _Other(_Biased):
        name = "other_band"
        bias: _Bias = _Bias(q=1.0)  # the same part's name, other settings

    with pytest.raises(ValueError, match="state part 'marker_bias' with other settings"):
        assemble(inputs, (_Biased(), _Other()), arm)
    with pytest.raises(ValueError, match="two sensors are named 'wrist'"):
        assemble(inputs, (WristBandSensor(), WristBandSensor()), arm)
    with pytest.raises(MissingStreamError, match="camera.csv's columns elbow_u,elbow_v"):
        assemble(inputs, (WristBandSensor(), load_sensor(MARKER)), arm)  # read without the marker
    # a gyroscope bias's part and prior come with the gyroscope sensor
    assert GyroBias().prior_sigma(inputs) == {"gyro_bias": 0.01}


def test_load_sensor_says_what_is_wrong_with_a_spec(tmp_path):
    (tmp_path / "s.py").write_text("X = 1\nclass NotASensor:\n    pass\n")
    (tmp_path / "broken.py").write_text("import no_such_module_here\n")
    for spec, message in (
        ("examples/elbow_marker.py", "expected PATH.py:ClassName"),
        (f"{tmp_path / 'missing.py'}:A", "no such file"),
        (f"{tmp_path / 's.py'}:NotASensor", "no sensor class 'NotASensor'"),
        (f"{tmp_path / 's.py'}:Absent", "no sensor class 'Absent'"),
        (f"{tmp_path / 'broken.py'}:A", "could not import it: ModuleNotFoundError"),
    ):
        with pytest.raises(SensorLoadError, match=message):
            load_sensor(spec)
    sensor = load_sensor(MARKER, synthetic_noise_px=0.5)
    assert isinstance(sensor, AbstractSensor) and sensor.synthetic_noise_px == 0.5


def test_the_command_line_refuses_a_sensor_it_cannot_use(marked, tmp_path, capsys):
    plain = tmp_path / "plain"
    assert main(["simulate", str(plain), "--seconds", "2", "--no-video"]) == 0
    capsys.readouterr()
    cases = (
        (
            ["replay", str(marked), "--mode", "geometric", "--sensor", MARKER],
            "mode 'geometric' fuses no other",
        ),
        (["replay", str(marked), "--mode", "ekf", "--sensor", "nofile.py:X"], "nofile.py: no such file"),
        (
            ["replay", str(plain), "--mode", "ekf", "--sensor", MARKER],
            "needs camera.csv's columns elbow_u,elbow_v",
        ),
        (["simulate", str(tmp_path / "v"), "--sensor", MARKER], "need --no-video"),
    )
    for argv, message in cases:
        assert main(argv) == 2, argv
        err = capsys.readouterr().err.strip()
        assert message in err and len(err.splitlines()) == 1, err
    assert not (tmp_path / "v").exists() and not (plain / "est_ekf.csv").exists()


def test_a_bad_cell_in_a_sensors_column_names_the_file_and_line(marked, tmp_path):
    import shutil

    folder = tmp_path / "bad"
    shutil.copytree(marked, folder)
    lines = (folder / "camera.csv").read_text().splitlines()
    cells = lines[3].split(",")
    cells[-1] = "abc"
    lines[3] = ",".join(cells)
    (folder / "camera.csv").write_text("\n".join(lines) + "\n")
    with pytest.raises(BadRowError, match=r"camera.csv:4: column 'elbow_v': expected a number, got 'abc'"):
        prepare(read_session(folder), sensors=(load_sensor(MARKER),))


class _Instant:
    """A clock far past every stamp: the live fusion releases each event as soon as it is queued."""

    def __call__(self):
        return 1e9

    def restart(self):
        pass


@pytest.mark.slow
def test_live_fusion_runs_a_users_sensor_as_a_replay_does(marked):
    """The elbow marker's samples pushed with the frames (``LiveFusion.push_frame``, as an emulated
    stream does): the live rows are the replay's with the marker, and not the replay's without it,
    even when the filter runs every event it can between the sensors' pushes."""
    import io
    import json
    import threading

    from estimator.app.live import CAMERA, IMU, live_fusion
    from estimator.replay import replay

    session = read_session(marked)
    mode = dataclasses.replace(get_mode("ekf"), extra_sensors=(load_sensor(MARKER),))
    out = io.StringIO()
    fusion = live_fusion(json.loads((marked / "session.json").read_text()), mode, out, _Instant())
    imu, cam = session.imu, session.camera
    pushes = [
        (float(t), 0, lambda t=t, r=r, p=p, y=y: fusion.push(IMU, float(t), fusion.imu_matrix([r, p, y])))
        for t, r, p, y in zip(imu["t"], imu["roll"], imu["pitch"], imu["yaw"], strict=True)
    ]
    marker = cam.numbers("elbow_u", "elbow_v")
    for t, u, v, m in zip(cam["t"], cam["u"], cam["v"], marker, strict=True):
        tracked = bool(np.isfinite([u, v]).all())
        extras = {"elbow_marker": (m, bool(np.isfinite(m).all()))}
        pushes.append(
            (float(t), 1, lambda t=t, uv=(u, v), a=tracked, e=extras: fusion.push_frame(float(t), uv, a, e))
        )
    # in time order, the filter running all it can after each push (the worst a loaded machine
    # does between the sensor threads' pushes), except that the first frame and every tenth reach
    # it after the next two IMU samples (the filter goes back over them, after the frame's marker)
    order = sorted(pushes, key=lambda p: p[:2])
    frames = [k for k, p in enumerate(order) if p[1] == 1]
    for k in reversed(frames[::10]):
        later = [j for j in range(k + 1, len(order)) if order[j][1] == 0][:2]
        if len(later) == 2 and all(order[j][1] == 0 for j in range(k + 1, later[-1] + 1)):
            order.insert(later[-1], order.pop(k))
    drained = threading.Event()
    drained.set()
    for _, _, push in order:
        push()
        fusion.run(drained)
    # a frame with a sensor the fusion does not run is refused whole, before anything is queued
    queued = len(fusion._heap)
    with pytest.raises(KeyError, match="no sensor 'elbow_markr'"):
        fusion.push_frame(99.0, (1.0, 2.0), True, {"elbow_markr": (np.zeros(2), True)})
    assert len(fusion._heap) == queued
    fusion.end(IMU)
    fusion.end(CAMERA)
    fusion.run(drained)
    rows = np.array([[float(x) for x in line.split(",")] for line in out.getvalue().splitlines()[1:]])
    with_marker = replay(session, mode).result
    without = replay(session, get_mode("ekf")).result
    assert len(rows) == len(cam) and fusion.late_events == 0 and fusion.rewinds >= len(frames[::10]) - 1
    np.testing.assert_allclose(rows[:, 4:7], np.asarray(with_marker.wrist), atol=1e-5)
    np.testing.assert_allclose(rows[:, 1:4], np.asarray(with_marker.elbow), atol=1e-5)
    assert np.abs(rows[:, 1:4] - np.asarray(without.elbow)).max() > 1e-4


def test_live_fusion_refuses_what_it_cannot_run():
    from estimator.app.live import live_fusion
    from estimator.modes import ModeParameterError

    with pytest.raises(ModeParameterError, match="shoulder=fixed, imu_model=euler"):
        live_fusion({}, get_mode("ekf", shoulder="free"), None)


def test_import_mocap_emits_the_sensors_column_with_the_virtual_camera(tmp_path, capsys):
    data = ROOT / "tests" / "data" / "ue-adl"
    out = tmp_path / "drink"
    base = ["import-mocap", str(data / "ADL001DR1_excerpt.csv"), "--static", str(data / "ADL001_static.csv")]
    base += ["--side", "R", "--out", str(out)]
    assert main(base + ["--sensor", MARKER]) == 2  # without --virtual-sensors
    assert "--sensor needs --virtual-sensors" in capsys.readouterr().err and not out.exists()
    assert main(base + ["--virtual-sensors", "--sensor", MARKER]) == 0
    assert "added elbow_u, elbow_v" in capsys.readouterr().out
    session = read_session(out)
    uv = session.camera.numbers("elbow_u", "elbow_v")
    t = np.asarray(session.camera["t"])
    elbow = np.stack([np.interp(t, session.truth["t"], session.truth[f"elbow_{a}"]) for a in "xyz"], -1)
    err = np.linalg.norm(uv - np.asarray(project(session.camera_model, jnp.asarray(elbow))), axis=1)
    assert np.isfinite(uv).all() and 1.5 < np.median(err) < 3.5  # 2 px per axis: a median of 2.4 px


def test_the_free_shoulder_is_its_file_and_its_registration():
    """The free shoulder's two sensors (the accelerometer moves it through the state part it is
    given), its state part and its settings are named in fusion/shoulder.py and registered in
    fusion/presets.py: no other file of the estimator names them, so adding it touched two."""
    names = re.compile(
        r"\b(ShoulderMotion|ShoulderTargetSensor|FreeShoulderSettings|free_shoulder_sensors|ShoulderPixel"
        r"|shoulder_process|shoulder_depth_std_m)\b"
    )
    found = {
        str(p.relative_to(ROOT)) for p in (ROOT / "estimator").rglob("*.py") if names.search(p.read_text())
    }
    assert found == {"estimator/fusion/shoulder.py", "estimator/fusion/presets.py"}
    # and the mode holds its settings all the same: by name, and as the sensors it builds
    mode = get_mode("ekf", shoulder="free", shoulder_std_m=0.05, shoulder_pixel_noise_px=2.5)
    assert (
        mode.shoulder_process.position_std == 0.05
        and mode.parameter_values()["shoulder_pixel_noise_px"] == 2.5
    )

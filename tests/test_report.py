"""`rigd report`: figures and page from simulated recordings; the lag, fits and windows
against known answers; missing topics and bad files."""

from __future__ import annotations

import importlib.util
import os
import re
import shutil
import sys
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
import pytest

from drivers.sim.scenarios import get_scenario
from drivers.sim.scene import Scene
from rigd.cli import main
from rigd.errors import InputError
from rigd.record.writer import Recorder
from rigd.report import (
    FIGURES,
    fit_linear,
    fit_scale,
    load,
    make_report,
    phase_lag,
    quiet_window,
)

REPO = Path(__file__).resolve().parents[1]
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
DELAY_S = 0.030


def _sim_recording() -> ModuleType:
    spec = importlib.util.spec_from_file_location("sim_recording",
                                                  REPO / "scripts" / "sim_recording.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules["sim_recording"] = mod
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def sim() -> ModuleType:
    return _sim_recording()


@pytest.fixture(scope="module")
def truth_rec(sim: ModuleType, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Sine slip, camera = truth at each later frame + 0.5 points noise, reference 30 ms late."""
    out = tmp_path_factory.mktemp("truth")
    path: Path = sim.build(out, "sine-slip", 3.0, reference_delay_s=DELAY_S, camera="truth",
                           images="middle")
    return path


@pytest.fixture(scope="module")
def estimator_rec(sim: ModuleType, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Braking ramp, every frame rendered and measured by SlipEstimator."""
    out = tmp_path_factory.mktemp("est")
    path: Path = sim.build(out, "braking-ramp", 0.8, reference_delay_s=DELAY_S,
                           camera="estimator", images="all")
    return path


def _check_outputs(out: Path) -> str:
    page = (out / "index.html").read_text()
    for name in FIGURES:
        data = (out / name).read_bytes()
        assert data.startswith(PNG_MAGIC), name
        assert f'src="{name}"' in page
    return page


# -- analysis against known answers ---------------------------------------------------------
@pytest.mark.parametrize("lag_s", [0.0173, -0.0420, 0.0])
def test_phase_lag_of_shifted_sines_to_a_fraction_of_a_millisecond(lag_s: float) -> None:
    rng = np.random.default_rng(1)
    t_a = np.arange(0, 4, 0.01) + rng.uniform(-1e-3, 1e-3, 400)  # camera: jittered 100 Hz
    t_b = np.arange(0, 4, 0.005)  # reference: 200 Hz

    def f(t: np.ndarray) -> np.ndarray:
        return -0.15 + 0.1 * np.sin(2 * np.pi * 1.3 * t) + 0.03 * np.sin(2 * np.pi * 3.1 * t)

    a = f(t_a) + 0.003 * rng.standard_normal(t_a.size)
    b = f(t_b - lag_s)
    b[100:140] = np.nan  # a gap in the reference
    got = phase_lag(t_a, a, t_b, b)
    assert got is not None and got.reliable
    assert abs(got.lag_s - lag_s) < 0.001
    assert got.peak_r > 0.95


def test_phase_lag_of_a_pure_ramp_is_flagged_unreliable() -> None:
    t = np.arange(0, 3, 0.01)
    got = phase_lag(t, -0.1 * t, t, -0.1 * (t - 0.03))
    assert got is not None and not got.reliable


def test_phase_lag_needs_overlapping_signals() -> None:
    t = np.arange(0, 1, 0.01)
    assert phase_lag(t, np.sin(t), t + 5.0, np.sin(t)) is None
    assert phase_lag(t[:5], t[:5], t, t) is None


def test_quiet_window_finds_the_quiet_stretch() -> None:
    rng = np.random.default_rng(2)
    t = np.arange(0, 10, 0.01)
    diff = rng.normal(0, 0.05, t.size)
    quiet = (t >= 6.0) & (t < 9.0)
    diff[quiet] = rng.normal(0.02, 0.002, int(quiet.sum()))
    win = quiet_window(t, diff, 3.0)
    assert win is not None
    assert abs(win[0] - 6.0) < 0.05 and abs(win[1] - 9.0) < 0.05


def test_fits_recover_scale_and_offset() -> None:
    x = np.linspace(200, 260, 50)
    fit = fit_linear(x, 0.31 - 4e-4 * (x - 230))
    assert fit is not None
    assert fit.scale == pytest.approx(-4e-4) and fit.offset == pytest.approx(0.31 + 0.092)
    k = fit_scale(np.array([1000.0, 2000.0, np.nan, 3000.0]), np.array([1.5, 3.0, 9.0, 4.5]))
    assert k is not None and k.scale == pytest.approx(1.5e-3) and k.offset == 0.0
    assert fit_linear(np.ones(10), np.arange(10.0)) is None  # no spread: no fit


# -- whole reports --------------------------------------------------------------------------
def test_report_of_known_lag(truth_rec: Path, tmp_path: Path,
                             capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "report"
    assert main(["report", str(truth_rec), "-o", str(out)]) == 0
    printed = capsys.readouterr().out
    m = re.search(r"phase lag: ([+-][0-9.]+) ms", printed)
    assert m is not None, printed
    assert abs(float(m.group(1)) * 1e-3 - DELAY_S) < 0.005
    page = _check_outputs(out)
    assert "phase lag" in page and m.group(1) in page
    assert "missing:" not in page  # every topic is there


def test_report_fits_match_the_simulated_geometry(truth_rec: Path, tmp_path: Path) -> None:
    result = make_report(truth_rec, tmp_path / "r")
    assert result.lag is not None and result.lag.reliable
    by_name = {f.file: f for f in result.figures}
    # the camera's scaled road speed follows GPS (truth px/s against truth m/s): the fit's
    # scale is the scene's metres per pixel of road at the contact
    cap = by_name["radius_speed.png"].caption
    assert "radius fit" in cap
    m = re.search(r"speed scale ([0-9.]+) mm/px", cap)
    assert m is not None, cap
    scene = Scene(get_scenario("sine-slip", duration_s=3.0))
    truths = [scene.truth(i) for i in range(1, scene.n_frames)]
    mm_per_px = 1e3 * float(np.mean([t.vehicle_speed_m_s / abs(t.v_road_contact_px_s)
                                      for t in truths]))
    assert float(m.group(1)) == pytest.approx(mm_per_px, rel=0.01)
    # Figure 3 from images around the middle, re-measured
    assert "re-run" in by_name["frame.png"].caption
    assert by_name["frame.png"].missing == ()


def test_report_of_an_estimated_run(estimator_rec: Path, tmp_path: Path) -> None:
    result = make_report(estimator_rec, tmp_path / "r")
    _check_outputs(tmp_path / "r")
    by_name = {f.file: f for f in result.figures}
    assert by_name["frame.png"].missing == ()
    assert "camera samples" in result.summary


def test_missing_topics_are_named_not_fatal(sim: ModuleType, tmp_path: Path) -> None:
    # only camera slip: no reference, WFT, laser, GPS, images or diagnostics
    rec = Recorder(tmp_path / "rec", prefix="slip-only").start()
    from rigd.measure.types import Reason, SlipSample

    for i in range(1, 50):
        t_ns = 10**12 + i * 10_000_000
        rec.log("/slip", SlipSample(i, t_ns, 0.01, -0.05, 950.0, 1000.0, 240.0, 30, 60, 3,
                                    1.0, 1.0, 0.0, True, Reason.OK), t_ns, t_ns)
    assert rec.close()
    out = tmp_path / "out"
    result = make_report(rec.paths[0], out)
    page = _check_outputs(out)
    missing = {f.file: " ".join(f.missing) for f in result.figures}
    assert "/slip/reference" in missing["slip.png"]
    assert "/wft" in missing["force_slip.png"]
    assert "GPS" in missing["radius_speed.png"]
    assert "/camera/image" in missing["frame.png"]
    assert "/diagnostics" in missing["health.png"]
    assert result.lag is None
    assert "missing:" in page and "not estimated" in page


def test_an_empty_recording_still_gives_a_page(tmp_path: Path) -> None:
    rec = Recorder(tmp_path / "rec", prefix="empty").start()
    assert rec.close()  # (the recorder's own config event is its one message)
    result = make_report(rec.paths[0], tmp_path / "out")
    _check_outputs(tmp_path / "out")
    assert all(f.missing for f in result.figures)


def _no_messages(tmp_path: Path, how: str) -> Path:
    path = tmp_path / f"{how}.mcap"
    if how == "truncated":  # as a crash leaves it: not one chunk complete
        rec = Recorder(tmp_path / "rec", prefix="cut").start()
        for i in range(200):
            rec.log("/gps", {"t_ns": i, "speed_m_s": 1.0, "fix_quality": 4, "valid": True}, i)
        assert rec.close()
        path.write_bytes(rec.paths[0].read_bytes()[:1000])
    else:  # finished, by another tool, with nothing in it
        from mcap.writer import Writer

        with path.open("wb") as f:
            w = Writer(f)
            w.start()
            w.finish()
    return path


@pytest.mark.parametrize("how", ["truncated", "finished"])
def test_a_recording_without_messages_exits_2_saying_so(
        tmp_path: Path, how: str, capsys: pytest.CaptureFixture[str]) -> None:
    """An MCAP file without a single message (cut at byte 1000) gave six figures of
    nothing, "wrote 6 figures" and exit 0."""
    path = _no_messages(tmp_path, how)
    assert main(["report", str(path), "-o", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert str(path) in err and "holds no readable messages" in err
    assert not (tmp_path / "out").exists()  # no page of empty figures


def test_figure3_from_recorded_features(tmp_path: Path) -> None:
    from drivers.camera.base import Frame
    from drivers.sim.scenarios import get_scenario
    from drivers.sim.scene import Scene

    scene = Scene(get_scenario("constant", duration_s=0.05))
    image = scene.render(2)
    rec = Recorder(tmp_path / "rec", prefix="feat").start()
    rec.log_image(Frame(7, 10**12, 10**12, image))
    rng = np.random.default_rng(3)
    x, y = rng.uniform(100, 500, 60), rng.uniform(200, 400, 60)
    rec.log("/features", {"frame": 7, "t_ns": 10**12, "x_px": x, "y_px": y,
                          "dx_px": np.full(60, 12.0), "dy_px": np.zeros(60),
                          "cls": np.repeat(np.array([0, 1, 2], np.int8), 20)}, 10**12)
    assert rec.close()
    result = make_report(rec.paths[0], tmp_path / "out")
    frame = {f.file: f for f in result.figures}["frame.png"]
    assert frame.missing == ()
    assert "frame 7 from /features" in frame.caption


@pytest.mark.parametrize("content", [b"", b"not an mcap file at all\x00\xff" * 40,
                                     b"\x89MCAP0\r\n" + b"\x13" * 300])
def test_corrupt_file_exits_2_naming_it(tmp_path: Path, content: bytes,
                                        capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(content)
    assert main(["report", str(bad), "-o", str(tmp_path / "out")]) == 2
    assert str(bad) in capsys.readouterr().err


def test_missing_file_exits_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["report", str(tmp_path / "none.mcap"), "-o", str(tmp_path / "o")]) == 2
    assert "none.mcap" in capsys.readouterr().err
    with pytest.raises(InputError):
        make_report(tmp_path / "none.mcap", tmp_path / "o")


def test_a_directory_or_fifo_is_named_as_one(tmp_path: Path, capsys: pytest.CaptureFixture[str]
                                     ) -> None:
    """`rigd report DIR.mcap` on a directory said "no such recording"; so did a FIFO."""
    folder = tmp_path / "run.mcap"
    folder.mkdir()
    assert main(["report", str(folder), "-o", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert str(folder) in err and "is a directory" in err and "no such" not in err
    fifo = tmp_path / "pipe.mcap"
    os.mkfifo(fifo)  # (opened, it would block until a writer came)
    assert main(["report", str(fifo), "-o", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert str(fifo) in err and "not a regular file" in err


def test_truncated_recording_is_reported_from_what_survives(truth_rec: Path,
                                                            tmp_path: Path) -> None:
    cut = tmp_path / "cut.mcap"
    data = truth_rec.read_bytes()
    cut.write_bytes(data[: len(data) * 9 // 10])  # as after a crash: no summary, no footer
    shutil.rmtree(tmp_path / "out", ignore_errors=True)
    result = make_report(cut, tmp_path / "out")
    _check_outputs(tmp_path / "out")
    from rigd.record.reader import open_recording

    survived = open_recording(cut).message_counts()
    assert survived.get("/slip", 0) > 0  # the first chunk is complete
    assert result.summary["topics"] == ", ".join(f"{t} ({n})" for t, n in survived.items())
    assert f"{survived['/slip'] - 1} (" in result.summary["camera samples"]  # less STARTING


def _slip_recording(directory: Path, slips: list[float]) -> Recorder:
    """A started recorder holding valid camera slip samples 10 ms apart (the caller adds
    what the test is about, then closes it)."""
    from rigd.measure.types import Reason, SlipSample

    rec = Recorder(directory, prefix="odd").start()
    for i, slip in enumerate(slips, start=1):
        t_ns = 10**12 + i * 10_000_000
        rec.log("/slip", SlipSample(i, t_ns, 0.01, slip, 950.0, 1000.0, 240.0, 30, 60, 3,
                                    1.0, 1.0, 0.0, True, Reason.OK), t_ns, t_ns)
    return rec


def test_malformed_diagnostics_are_skipped_and_said(tmp_path: Path,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    """Fuzzed: a health message whose drops were a list next to one with a dict of
    counters ended the report in a TypeError (sorting str and int keys)."""
    rec = _slip_recording(tmp_path / "rec", [-0.05] * 40)
    for j, drops in enumerate([{"queue": 0}, [1, 2], {"queue": 3}, "many"]):
        rec.log("/diagnostics", {"t_ns": 10**12 + j * 100_000_000, "fps": 100.0,
                                 "drops": drops, "frame_to_can_latency_ms": 4.0},
                10**12 + j * 100_000_000)
    assert rec.close()
    out = tmp_path / "out"
    assert main(["report", str(rec.paths[0]), "-o", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "2 malformed /diagnostics messages skipped" in printed
    _check_outputs(out)
    data = load(rec.paths[0])
    assert data.diag_health is not None and len(data.diag_health) == 2  # the two good ones
    assert data.drops["queue"].tolist() == [0.0, 3.0]


@pytest.mark.parametrize("slips, wild", [
    ([1e308 if i % 2 else -1e308 for i in range(40)], 40),  # every sample absurd
    ([1e308 if i == 20 else -0.05 + 1e-3 * i for i in range(40)], 1),  # one among good ones
    ([-1e13 if i == 5 else -0.05 for i in range(40)], 1),  # (the recorder writes inf as null)
])
def test_absurd_slip_values_are_treated_as_missing(tmp_path: Path, slips: list[float],
                                                   wild: int,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    """Fuzzed: valid samples with a slip of +-1e308 ended the report in matplotlib's "Axis
    limits cannot be NaN or Inf" (100 * 1e308 is inf)."""
    rec = _slip_recording(tmp_path / "rec", slips)
    assert rec.close()
    out = tmp_path / "out"
    assert main(["report", str(rec.paths[0]), "-o", str(out)]) == 0
    printed = capsys.readouterr().out
    assert f"/slip: {wild} values infinite or beyond" in printed
    _check_outputs(out)
    data = load(rec.paths[0])
    assert data.slip is not None
    got = data.slip.col("slip")
    assert int(np.isnan(got).sum()) == wild
    assert np.all(np.abs(got[np.isfinite(got)]) < 1)  # the good ones kept
    valid = f"{100 * (len(slips) - wild) / len(slips):.1f} % valid"
    assert valid in make_report(rec.paths[0], out).summary["camera samples"]


@pytest.mark.parametrize("t_host_ns", [2**63, "soon", 10**30])
def test_a_wild_frame_arrival_time_does_not_end_the_report(tmp_path: Path, t_host_ns: Any,
                                                           capsys: pytest.CaptureFixture[str]
                                                           ) -> None:
    """Found with the fuzzed cases: a /camera/frame_info t_host_ns of 2**63 asked the
    health figure for 18e9 half-second bins (MemoryError), one of "soon" was int()ed
    (ValueError); one beyond uint64 is no time either (the log time is used instead)."""
    rec = _slip_recording(tmp_path / "rec", [-0.05] * 150)
    for i in range(1, 151):  # 1.5 s: three frame-rate bins
        t_ns = 10**12 + i * 10_000_000
        rec.log("/camera/frame_info", {"seq": i, "t_device_ns": t_ns, "status": 0,
                                       "t_host_ns": t_host_ns if i == 20 else t_ns}, t_ns)
    assert rec.close()
    out = tmp_path / "out"
    assert main(["report", str(rec.paths[0]), "-o", str(out)]) == 0
    _check_outputs(out)
    fi = load(rec.paths[0]).frame_info
    assert fi is not None and len(fi) == 150
    if not isinstance(t_host_ns, int) or t_host_ns >= 2**64:
        assert float(fi.t_s.max()) < 2.0  # its log time, inside the run


def test_a_sensor_time_beyond_uint64_is_its_log_time(tmp_path: Path) -> None:
    """A /gps t_ns of 10**400 made the whole report an InputError ("int too large", from
    math.isfinite) instead of one message falling back on its log time."""
    rec = _slip_recording(tmp_path / "rec", [-0.05] * 40)
    for i in range(1, 41):
        t_ns = 10**12 + i * 10_000_000
        rec.log("/gps", {"t_ns": 10**400 if i == 7 else t_ns, "speed_m_s": 3.0,
                         "fix_quality": 4, "valid": True}, t_ns)
    assert rec.close()
    gps = load(rec.paths[0]).gps
    assert gps is not None and len(gps) == 40 and float(gps.t_s.max()) < 1.0


def test_a_corrupt_chunk_of_an_unfinished_recording_is_noted(tmp_path: Path) -> None:
    """Its channels die with it (no summary defines them again): the messages after it on
    those channels are counted, with the chunk, not silently left out (in the notes, or,
    as here where nothing readable is left, in the refusal)."""
    from mcap.reader import make_reader

    from rigd.measure.types import Reason, SlipSample

    with Recorder(tmp_path / "rec", prefix="slip", chunk_size=4096) as rec:
        for i in range(1, 200):
            t_ns = 10**12 + i * 10_000_000
            rec.log("/slip", SlipSample(i, t_ns, 0.01, -0.05, 950.0, 1000.0, 240.0, 30, 60, 3,
                                        1.0, 1.0, 0.0, True, Reason.OK), t_ns, t_ns)
    path = rec.paths[0]
    with open(path, "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes  # type: ignore[union-attr]
    first, last = chunks[0], chunks[-1]
    assert len(chunks) > 3
    data = bytearray(path.read_bytes()[: last.chunk_start_offset + last.chunk_length])
    data[first.chunk_start_offset + first.chunk_length // 2] ^= 0xFF
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    # the only channel was defined in that chunk: nothing readable is left, and the
    # refusal says what was lost, and why
    with pytest.raises(InputError, match=r"1 corrupt records skipped, [1-9]\d* messages "
                       r"whose channel was defined only in a corrupt record"):
        make_report(bad, tmp_path / "out")

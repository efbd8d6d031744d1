"""The command line's words: one line `rhalc-viz: error: ...` and exit code 2 for every bad input, with
nothing left behind; --help as tyro prints it; the run summary; a quiet export."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from rhalc_viz import cli
from rhalc_viz.cli import main
from rhalc_viz.experiments import run as run_module
from rhalc_viz.sim.config import SimConfig
from rhalc_viz.sim.laps import Laps
from rhalc_viz.sim.metrics import RaceResult, RunMetrics
from rhalc_viz.track import Track

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "online-al-seed0"


def _with_out(argv: list[str], out: Path) -> list[str]:
    """`argv` with --out OUT after the command, for the commands that write into a folder."""
    return [argv[0], "--out", str(out), *argv[1:]] if argv[0] in ("run", "sweep", "reproduce", "bench") else argv


def _one_error_line(capsys, argv: list[str]) -> str:
    with pytest.raises(SystemExit) as exit_:
        main(argv)
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    lines = err.strip("\n").split("\n")
    assert len(lines) == 1 and lines[0].startswith("rhalc-viz: error: "), err
    return lines[0]


# tyro's parse errors (each a framed box of several lines before) and the --dataset files. The needles
# are what any tyro release since the lowest admitted (0.9.2, whose own lines differ) must say.
BAD = {
    "choice": (["run", "--scenario", "nosuch"], ["--scenario", "'nosuch'", "online-al", "online-noal", "race"]),
    "float": (["run", "--v-ref", "abc"], ["--v-ref", "'abc'", "not a number", "FLOAT"]),
    "optional int": (["run", "--steps", "x"], ["--steps", "'x'", "not a whole number"]),
    "int": (["serve", "--port", "x"], ["--port", "'x'", "not a whole number"]),
    "float of serve": (["serve", "--speed", "abc"], ["--speed", "'abc'", "not a number"]),
    "unknown option": (["run", "--nosuch"], ["--nosuch", "rhalc-viz run --help"]),
    "other command's option": (["run", "--seeds", "3"], ["--seeds"]),
    "missing value": (["run", "--steps"], ["--steps"]),
    "stray value": (["run", "--record", "3"], ["unrecognized", "3"]),
    "tuple of floats": (["reproduce", "--kappas", "a"], ["--kappas", "'a'", "FLOAT"]),
    "unknown command": (["nosuchcmd"], ["'nosuchcmd'", "serve, run, reproduce, sweep, bench, replay"]),
    "reproduce seeds": (["reproduce", "--seeds", "0"], ["--seeds", "got 0"]),
}


# The README's commands with a bad value: one line already; kept so that they stay one line.
README = {
    "track name": (["run", "--track", "nosuch"], ["'nosuch'", "ucb, upenn"]),
    "negative speed": (["run", "--v-ref", "-1"], ["--v-ref", "-1.0"]),
    "serve speed": (["serve", "--speed", "-2"], ["--speed", "-2.0"]),
    "grid": (["sweep", "--grid", "gamma"], ["--grid", "gamma"]),
    "grid value": (["sweep", "--grid", "gamma=0,x"], ["--grid", "gamma=x"]),
    "grid file": (["sweep", "--grid-file", "nope.toml"], ["--grid-file", "nope.toml"]),
}


@pytest.mark.parametrize("argv, needles", [*BAD.values(), *README.values()], ids=[*BAD, *(f"README {k}" for k in README)])
def test_a_bad_option_is_one_line_and_exit_2(tmp_path, capsys, argv, needles):
    out = tmp_path / "out"
    line = _one_error_line(capsys, _with_out(argv, out))
    for needle in needles:
        assert needle in line, line
    assert not out.exists()


def test_a_missing_replay_folder_is_one_line(tmp_path, capsys):
    line = _one_error_line(capsys, ["replay", str(tmp_path / "nosuch"), "--export", str(tmp_path / "out")])
    assert "nosuch: no such run folder" in line
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("content, needle", [
    ("object", "it holds Python objects, not number arrays"),
    ("text", "not a zip archive"),
    ("other arrays", "missing array(s) xp, dx, dy, dtheta (it has X), so not a dataset written by rhalc-viz"),
])
def test_a_bad_dataset_names_the_file_and_leaves_no_folder(tmp_path, capsys, content, needle):
    bad = tmp_path / "bad.npz"
    if content == "object":
        np.savez(bad, xp=np.array([object()], dtype=object))
    elif content == "text":
        bad.write_text("hello")
    else:
        np.savez(bad, X=np.zeros(3))
    out = tmp_path / "out"
    line = _one_error_line(capsys, ["run", "--scenario", "race", "--dataset", str(bad), "--out", str(out)])
    assert line.startswith(f"rhalc-viz: error: {bad}: ") and needle in line, line
    assert "pickle" not in line
    assert not out.exists()


def test_a_run_that_fails_removes_only_the_folders_it_made(tmp_path, monkeypatch):
    def boom(self, *args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(run_module.Simulation, "run", boom)
    config = SimConfig(track="ucb", steps=1)
    with pytest.raises(KeyboardInterrupt):
        run_module.run_scenario(config, tmp_path / "new" / "run")
    assert list(tmp_path.iterdir()) == []
    kept = tmp_path / "mine"
    (kept / "notes").mkdir(parents=True)
    with pytest.raises(KeyboardInterrupt):
        run_module.run_scenario(config, kept / "run")
    assert sorted(p.name for p in kept.iterdir()) == ["notes"]
    with pytest.raises(KeyboardInterrupt):
        run_module.run_scenario(config, kept)
    assert kept.is_dir()  # it was there before: never removed


def test_help_is_tyros_and_exits_0(capsys):
    for argv, needle in ((["--help"], "usage: rhalc-viz"), (["run", "--help"], "usage: rhalc-viz run")):
        with pytest.raises(SystemExit) as exit_:
            main(argv)
        assert exit_.value.code == 0
        printed = capsys.readouterr()
        assert printed.out.startswith(needle) and printed.err == ""
    head = " ".join(printed.out.split("\n")[:6])
    assert "--v-ref" in printed.out and "FLOAT" in printed.out and "replay.npz" in head


def test_a_box_of_another_shape_is_cut_to_its_message():
    drawn = ("╭─ Something new ──────╮\n│ A message that tyro │\n│ wraps.              │\n"
             "│ ─────────────────── │\n│ For full helptext   │\n╰─────────────────────╯\n")
    plain = " Something new \n ---------- \n  A message that tyro \n  wraps. \n  ---------- \n  For full helptext \n"
    for box in (drawn, plain):  # tyro draws the box on a UTF-8 stdout only
        assert cli._condense(box, "run") == "A message that tyro wraps."
    assert cli._condense("\nplain words\nmore\n", "run") == "plain words"
    assert cli._condense("", "run") == "invalid arguments"


def _closed_race(config: SimConfig, v: float) -> RaceResult:
    """A race lap on ucb at the start line, driven at speed `v` until it ends."""
    track = Track.from_name("ucb")
    laps = Laps(config)
    laps.start(track, track.centre_line(10)[0], fresh=True)
    while True:
        laps.advance(track, track.centre_line(10)[0], "racing", 0.1)
        laps.watch_stall(v)
        if laps.lap_ends(track, config.v_ref):
            break
    laps.close("ucb", track)
    return RaceResult(**laps.races["ucb"])


def test_a_race_lap_says_how_it_ended():
    slow = _closed_race(SimConfig(lap_time_factor=0.05, stall_steps=1000), v=1.0)
    assert (slow.completed, slow.crashed, slow.stalled) == (False, False, False)
    assert slow.verdict == "given up at the time limit"
    stalled = _closed_race(SimConfig(stall_steps=5), v=0.0)
    assert stalled.stalled and stalled.steps == 5 and stalled.verdict == "stalled"


def test_the_summary_says_what_mae_is_and_how_the_races_ended(capsys):
    race = {"crash_step": None, "crash_s": None, "tracking_rmse": 0.05, "max_lateral": 0.1}
    metrics = RunMetrics.from_dict({
        "scenario": "online-al", "seed": 0, "track": None, "objective": "logdet", "n_data": 60,
        "model_quality": {"gp_x": {"rmse": 0.0079, "mae": 0.042}},
        "races": {"upenn": {**race, "completed": False, "crashed": False, "stalled": True, "steps": 89},
                  "ucb": {**race, "completed": False, "crashed": False, "stalled": False, "steps": 300}},
        "scp": {}, "learning_crashes": 0, "safety": {},
    })
    cli._print_summary(metrics, Path("out/run"))
    out = capsys.readouterr().out
    assert "gp_x      RMSE 0.0079  max abs error 0.0420" in out
    assert "race upenn: stalled, 89 steps" in out
    assert "race ucb: given up at the time limit, 300 steps" in out
    assert "not finished" not in out and "MAE" not in out


def test_an_export_prints_only_where_it_wrote(tmp_path, capsys):
    share = tmp_path / "share"
    main(["replay", str(EXAMPLE), "--export", str(share)])
    printed = capsys.readouterr()
    assert printed.out == f"wrote {share}\n", printed.out  # no banner of viser's throwaway server
    assert (share / "recording.viser").is_file()

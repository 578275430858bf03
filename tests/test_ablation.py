"""tools/ablate.py and pillar_od.ablation: table definitions, planning, skipping finished
runs, resuming started ones, rendering mean and spread, and one tiny table end to end."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from pillar_od.ablation import ABLATION_DIR, Row, Table, collect, frame_cache_overrides, load_table, plan, render
from pillar_od.config import load_config
from pillar_od.configtools import ConfigError

from .tools import FAST_RUN, load_tool

TABLES = sorted(p.stem for p in ABLATION_DIR.glob("*.yaml"))


@pytest.mark.parametrize("name", TABLES)
def test_every_row_of_every_table_is_a_valid_config(name):
    table = load_table(name)
    for preset in {table.preset, table.tiny_preset}:
        for row in table.rows:
            load_config(preset, list(row.overrides))  # raises ConfigError naming the key


def fake_metrics(bev: float, three_d: float) -> dict:
    names = ["OBJECT_TYPE_TYPE_VEHICLE_LEVEL_1"] + [
        f"RANGE_TYPE_VEHICLE_{r}_LEVEL_1" for r in ("[0, 30)", "[30, 50)", "[50, +inf)")
    ]
    return {
        "bev": {n: {"AP": bev, "APH": bev} for n in names},
        "3d": {n: {"AP": three_d, "APH": three_d} for n in names},
    }


def test_collect_and_render_give_mean_and_half_range(tmp_path):
    table = Table("t", "caption", "VEHICLE", "p", "p", (Row("A", ("x=1",)), Row("B")))
    runs = plan(table, 2, tmp_path)
    assert [r.directory.relative_to(tmp_path).as_posix() for r in runs] == [
        "t/a/seed0",
        "t/a/seed1",
        "t/b/seed0",
        "t/b/seed1",
    ]
    for run, (bev, three_d) in zip(runs[:3], [(0.5, 0.2), (0.7, 0.4), (0.9, 0.8)]):
        run.directory.mkdir(parents=True)
        (run.directory / "metrics.json").write_text(json.dumps(fake_metrics(bev, three_d)))
    results = collect(table, runs)
    assert results[0].mean("bev")[0] == pytest.approx(60.0) and results[0].spread("3d")[0] == pytest.approx(10.0)
    assert results[1].seeds == [0] and math.isnan(results[1].spread("bev")[0])
    text = render(table, results, 2)
    assert "| A | 2/2 | 60.00 ± 10.00 |" in text and "| B | 1/2 | 90.00 |" in text


def test_finished_runs_are_skipped_and_started_ones_resumed(tmp_path):
    table = Table("t", "c", "VEHICLE", "preset_x", "preset_x", (Row("A", ("model.interpolation=nearest",)),))
    (run,) = plan(table, 1, tmp_path)
    fresh = run.command("preset_x")
    assert "--config" in fresh and "model.interpolation=nearest" in fresh and "train.seed=0" in fresh
    run.directory.mkdir(parents=True)
    (run.directory / "last.pt").write_bytes(b"")
    resumed = run.command("preset_x", ("train.max_minutes=5",))
    assert resumed[resumed.index("--resume") + 1] == str(run.directory / "last.pt") and "--config" not in resumed
    assert "train.max_minutes=5" in resumed
    (run.directory / "metrics.json").write_text("{}")
    assert run.finished


def test_bad_table_files_are_refused_with_the_reason(tmp_path):
    path = tmp_path / "bad.yaml"
    path.write_text("caption: x\nclass: vehicle\npreset: synthetic_tiny\nrows:\n  - {set: []}\n")
    with pytest.raises(ConfigError, match="has no name"):
        load_table(path)
    path.write_text("caption: x\nclass: vehicle\npreset: p\nrows:\n  - {name: a, paper: {bev: [1, 2]}}\n")
    with pytest.raises(ConfigError, match="paper.bev"):
        load_table(path)
    with pytest.raises(ConfigError, match="known: .*table6"):
        load_table("no_such_table")


@pytest.mark.slow
def test_a_tiny_table_trains_evaluates_and_renders(tmp_path):
    spec = tmp_path / "mini.yaml"
    spec.write_text(
        "caption: mini\nclass: vehicle\npreset: synthetic_tiny\nrows:\n"
        "  - {name: Nearest, set: [model.interpolation=nearest]}\n"
        "  - {name: Bilinear, set: [model.interpolation=bilinear]}\n"
    )
    fast = [s for s in FAST_RUN if s != "train.evaluate=false"] + ["train.val_pictures=0", "data.num_workers=0"]
    argv = [
        str(spec),
        "--seeds",
        "1",
        "--out",
        str(tmp_path / "out"),
        "--device",
        "cpu",
        "--threads",
        "1",
        "--parallel",
        "2",
    ] + [a for s in fast for a in ("--set", s)]
    ablate = load_tool("ablate")
    assert ablate.main(argv) == 0
    text = Path(tmp_path / "out" / "mini" / "table.md").read_text()
    assert "| Nearest | 1/1 |" in text and "| Bilinear | 1/1 |" in text
    # Everything finished: a second call trains nothing and renders the same table.
    assert ablate.main(argv) == 0
    assert Path(tmp_path / "out" / "mini" / "table.md").read_text() == text


class FakeTraining:
    """Stands in for ``subprocess.Popen`` of a training run: writes the run's metrics at
    once and counts how many runs were started."""

    started: list[str] = []

    def __init__(self, command, stdout=None, stderr=None, env=None):
        directory = Path(command[command.index("--out") + 1])
        FakeTraining.started.append(str(directory))
        (directory / "metrics.json").write_text(json.dumps(fake_metrics(0.5, 0.25)))

    def poll(self):
        return 0


def test_runs_of_one_configuration_train_once_and_other_tables_adopt_them(tmp_path, monkeypatch):
    import pillar_od.ablation as ablation

    monkeypatch.setattr(ablation.subprocess, "Popen", FakeTraining)
    FakeTraining.started = []
    # "Bilinear" is the preset's default: rows a and b of table t are one configuration.
    t = Table(
        "t", "c", "VEHICLE", "synthetic_tiny", "synthetic_tiny", (Row("A"), Row("B", ("model.interpolation=bilinear",)))
    )
    u = Table(
        "u",
        "c",
        "VEHICLE",
        "synthetic_tiny",
        "synthetic_tiny",
        (Row("C", ("model.interpolation=bilinear",)), Row("D", ("model.interpolation=nearest",))),
    )
    runs_t = plan(t, 2, tmp_path)
    assert runs_t[0].key("synthetic_tiny") == runs_t[2].key("synthetic_tiny") != runs_t[1].key("synthetic_tiny")
    ablation.execute(runs_t, "synthetic_tiny", parallel=4, poll_s=0, root=tmp_path)
    assert sorted(FakeTraining.started) == [str(runs_t[0].directory), str(runs_t[1].directory)]
    assert all(r.finished for r in runs_t)
    assert (runs_t[2].directory / "same_as.txt").read_text().strip() == str(runs_t[0].directory)
    FakeTraining.started = []
    runs_u = plan(u, 2, tmp_path)
    ablation.execute(runs_u, "synthetic_tiny", parallel=4, poll_s=0, root=tmp_path)
    assert sorted(FakeTraining.started) == [str(runs_u[2].directory), str(runs_u[3].directory)]  # only D trains
    assert (runs_u[1].directory / "same_as.txt").read_text().strip() == str(runs_t[1].directory)
    # A shared override that changes training (a --set) is another key; where the frame
    # cache lives is not (each GPU machine has its own, and finished runs travel between them).
    assert runs_u[0].key("synthetic_tiny", ("train.lr_peak=0.01",)) != runs_u[0].key("synthetic_tiny")
    other_cache = frame_cache_overrides("synthetic_tiny", tmp_path / "elsewhere")
    assert other_cache and runs_u[0].key("synthetic_tiny", other_cache) == runs_u[0].key("synthetic_tiny")
    frames_of_another_sensor = (*other_cache, "data.synthetic.sensor.num_beams=16")
    assert runs_u[0].key("synthetic_tiny", frames_of_another_sensor) != runs_u[0].key("synthetic_tiny")


def test_the_frame_cache_is_filled_once_and_holds_the_generated_frames(tmp_path):
    import numpy as np

    from pillar_od.ablation import frame_cache_overrides, prepare_frames
    from pillar_od.data.synthetic.cache import FrameCache
    from pillar_od.data.synthetic.generate import generate_frame

    assert frame_cache_overrides("kitti_car", tmp_path) == ()
    (cache,) = frame_cache_overrides("synthetic_tiny", tmp_path)
    assert cache == f"data.synthetic.cache_dir={tmp_path.resolve() / 'frames'}"
    sizes = ("data.synthetic.train_frames=3", "data.synthetic.val_frames=2")
    table = Table(
        "t", "c", "VEHICLE", "synthetic_tiny", "synthetic_tiny", (Row("A"), Row("B", ("model.interpolation=nearest",)))
    )
    runs = plan(table, 1, tmp_path)
    assert prepare_frames(runs, "synthetic_tiny", (cache, *sizes), workers=2) == 5  # one dataset for both rows
    assert prepare_frames(runs, "synthetic_tiny", (cache, *sizes), workers=2) == 0
    config = load_config("synthetic_tiny", [cache, *sizes]).data.synthetic
    cached = FrameCache(config.cache_dir, config.cache_key()).load("val", 1)
    assert np.array_equal(cached.points.numpy(), generate_frame(config, "val", 1).points.numpy())


class SlowTraining:
    """A training run that ends on its third poll; counts how many run at once."""

    started: list[str] = []
    running = 0
    most_at_once = 0

    def __init__(self, command, stdout=None, stderr=None, env=None):
        self.directory = Path(command[command.index("--out") + 1])
        self.polls = 0
        SlowTraining.started.append(str(self.directory))
        SlowTraining.running += 1
        SlowTraining.most_at_once = max(SlowTraining.most_at_once, SlowTraining.running)

    def poll(self):
        self.polls += 1
        if self.polls < 3:
            return None
        (self.directory / "metrics.json").write_text(json.dumps(fake_metrics(0.5, 0.25)))
        SlowTraining.running -= 1
        return 0


def test_tables_named_together_train_as_one_pool_and_share_rows(tmp_path, monkeypatch):
    """``ablate.py A B --parallel 3``: B's rows start while A's still run (one pool), the
    row the two share trains once, and each table is rendered."""
    import pillar_od.ablation as ablation

    monkeypatch.setattr(ablation.subprocess, "Popen", SlowTraining)
    monkeypatch.setattr(ablation.time, "sleep", lambda s: None)
    SlowTraining.started, SlowTraining.running, SlowTraining.most_at_once = [], 0, 0
    tables = {"a": ["model.interpolation=nearest", "model.interpolation=bilinear"], "b": ["", "train.lr_peak=0.01"]}
    for name, rows in tables.items():
        lines = [f"caption: {name}", "class: vehicle", "preset: synthetic_tiny", "rows:"]
        lines += [f"  - name: row{i}\n    set: [{r}]" for i, r in enumerate(rows)]
        (tmp_path / f"{name}.yaml").write_text("\n".join(lines) + "\n")
    out = tmp_path / "out"
    argv = [str(tmp_path / "a.yaml"), str(tmp_path / "b.yaml"), "--seeds", "1", "--out", str(out)]
    ablate = load_tool("ablate")
    assert ablate.main(argv + ["--parallel", "3", "--no-frame-cache"]) == 0
    # b's row0 is the preset's default, a's bilinear row: trained once, adopted by the other;
    # b's row1 started while a's two ran.
    trained = [out / "a" / "row0" / "seed0", out / "a" / "row1" / "seed0", out / "b" / "row1" / "seed0"]
    assert sorted(SlowTraining.started) == sorted(map(str, trained))
    assert SlowTraining.most_at_once == 3
    assert (out / "b" / "row0" / "seed0" / "same_as.txt").read_text().strip() == str(out / "a" / "row1" / "seed0")
    assert "| row0 | 1/1 |" in (out / "b" / "table.md").read_text()
    assert "| row1 | 1/1 |" in (out / "a" / "table.md").read_text()


def test_a_field_at_its_key_neutral_value_leaves_the_run_key_unchanged():
    from pillar_od.ablation import KEY_NEUTRAL_DEFAULTS

    assert KEY_NEUTRAL_DEFAULTS[("loss", "center_region")] == 1.0
    table = Table("t", "c", "VEHICLE", "synthetic_tiny", "synthetic_tiny", (Row("A"),))
    run = plan(table, 1, Path("/nonexistent"))[0]
    assert run.key("synthetic_tiny", ("loss.center_region=1.0",)) == run.key("synthetic_tiny")
    assert run.key("synthetic_tiny", ("loss.center_region=0.5",)) != run.key("synthetic_tiny")


def test_the_recorded_gpu_runs_still_match_their_configuration(tmp_path):
    """docs/ablation_runs.tgz holds the finished GPU runs that later calls skip or adopt:
    each one's recorded key must be the key its table row has now. A config field added
    with a default that trains what was trained before belongs in KEY_NEUTRAL_DEFAULTS; a
    change of what is trained makes those runs stale (rerun them, or drop them from the
    archive)."""
    import tarfile

    from pillar_od.ablation import frame_cache_overrides, load_table

    archive = Path(__file__).resolve().parents[1] / "docs" / "ablation_runs.tgz"
    with tarfile.open(archive) as tar:
        tar.extractall(tmp_path, filter="data")
    root = tmp_path / "runs" / "ablations"
    checked = 0
    for folder in sorted(p for p in root.iterdir() if p.is_dir()):
        table = load_table(folder.name)
        shared = frame_cache_overrides(table.preset, root)
        for run in plan(table, 2, root):
            recorded = run.directory / "key.txt"
            if recorded.is_file():
                assert recorded.read_text().strip() == run.key(table.preset, shared), run.directory
                checked += 1
    assert checked >= 40

"""The benchmarks: BD-rate arithmetic, and each command end to end on a tiny clip."""

from __future__ import annotations

import csv
import json
import math

import pytest
from click.testing import CliRunner

from nfcodec.bench.rd import OTHER_COLOURS, Point, bd_rate, colours, parse_setting
from nfcodec.bench.table import FIELDS
from nfcodec.bench.table import read as read_table
from nfcodec.cli import cli
from nfcodec.encoder import PRESETS, EncodeSettings
from nfcodec.encoder.presets import with_iterations
from nfcodec.errors import SettingsError
from nfcodec.version import __version__

from ..conftest import SYNTHETIC

#: Every test here encodes real frames end to end (see pyproject.toml).
pytestmark = pytest.mark.slow


def curve(codec: str, rates: list[float], psnrs: list[float]) -> list[Point]:
    return [Point(codec, str(r), 1, int(r), p, p, 0.0) for r, p in zip(rates, psnrs)]


def test_bd_rate_of_a_curve_at_half_the_bytes_is_minus_50_percent():
    reference = curve("x", [1000, 2000, 4000, 8000], [30, 33, 36, 39])
    assert bd_rate(reference, reference) == pytest.approx(0.0, abs=1e-9)
    assert bd_rate(reference, curve("y", [500, 1000, 2000, 4000], [30, 33, 36, 39])) == pytest.approx(-50.0, abs=1e-6)
    assert bd_rate(reference, curve("y", [2000, 4000, 8000, 16000], [30, 33, 36, 39])) == pytest.approx(100.0, abs=1e-6)
    assert math.isnan(bd_rate(reference, curve("y", [10, 20], [10, 12])))  # no common PSNR range
    dominated = curve("y", [500, 1000, 2000, 4000, 3000], [30, 33, 36, 39, 31])  # 3000 B for 31 dB: never picked
    assert bd_rate(reference, dominated) == pytest.approx(-50.0, abs=1e-6)


def test_settings_parse_and_refuse_nonsense():
    codec = parse_setting("l1e-3:r8:k10:p30", "draft")
    assert codec.setting == "l1e-3:r8:k10:p30"
    assert codec.settings == EncodeSettings(preset="draft", rd_lambda=1e-3, rank=8, keyint=10, target_psnr=30.0)
    assert parse_setting("r4").settings == EncodeSettings(rank=4)
    assert parse_setting("l1e-4:s1").settings == EncodeSettings(rd_lambda=1e-4, seed=1)
    with pytest.raises(SettingsError, match="rank must be"):
        parse_setting("r0")
    with pytest.raises(SettingsError, match="rd_lambda must be"):
        parse_setting("l-1")
    with pytest.raises(SettingsError, match="lLAMBDA"):
        parse_setting("int6:r4")


def test_bench_rd_prints_writes_and_compares(tmp_path):
    args = ["bench", "rd", str(SYNTHETIC), "--frames", "3", "--size", "32x24", "--preset", "draft",
            "--settings", "l0:r4:k2,l2e-2:r4,l1e-3:p28", "--crf", "20,35,50",
            "--csv", str(tmp_path / "rd.csv"), "--json", str(tmp_path / "rd.json")]
    result = CliRunner().invoke(cli, args)
    assert result.exit_code == 0, result.output
    assert "BD-rate of nfcodec against libx264" in result.output and "libx265" in result.output
    rows = list(csv.DictReader(open(tmp_path / "rd.csv")))
    assert [r["codec"] for r in rows] == ["nfcodec"] * 3 + ["libx264"] * 3 + ["libx265"] * 3
    x264 = [float(r["psnr_mean"]) for r in rows if r["codec"] == "libx264"]
    assert x264[0] > x264[1] > x264[2] > 15  # lower CRF, higher quality
    ours = {r["setting"]: r for r in rows if r["codec"] == "nfcodec"}
    assert float(ours["l2e-2:r4"]["bytes_total"]) < float(ours["l0:r4:k2"]["bytes_total"])
    assert all(int(r["iframe_bytes"]) + int(r["pframe_bytes"]) < int(r["bytes_total"]) for r in ours.values())
    assert int(ours["l0:r4:k2"]["iframes"]) == 2 and int(ours["l2e-2:r4"]["iframes"]) == 1  # keyint 2: frames 0, 2
    keyed = ours["l0:r4:k2"]  # its one P-frame's bytes, not spread over the frames after frame 0
    assert f"{int(keyed['pframe_bytes']):.1f}" in next(line for line in result.output.splitlines() if "l0:r4:k2" in line)
    assert set(json.load(open(tmp_path / "rd.json"))["bd_rate_percent"]) == {"libx264", "libx265"}
    # an earlier run's points as the baseline, over a PSNR range
    again = CliRunner().invoke(cli, args[:9] + ["--settings", "l1e-3:r4", "--crf", "20,35", "--baseline",
                                                str(tmp_path / "rd.csv"), "--baseline-label", "before",
                                                "--psnr-range", "10,60"])
    assert again.exit_code == 0, again.output
    assert "BD-rate of nfcodec against before over 10-60 dB" in again.output


def test_bench_rd_appends_to_the_table_and_plots_from_it(tmp_path):
    """Two runs append to one tidy table; the second compares with the first's release by version,
    and ``bench plot`` draws and rates a release from the table alone."""
    table = tmp_path / "rd.csv"
    args = ["bench", "rd", str(SYNTHETIC), "--frames", "2", "--size", "32x24", "--preset", "draft",
            "--settings", "l2e-2:r4,l1e-3:r4", "--crf", "20,40", "--table", str(table)]
    assert CliRunner().invoke(cli, args).exit_code == 0
    rows = list(csv.DictReader(open(table)))
    assert tuple(rows[0]) == FIELDS and len(rows) == 6
    ours = [r for r in rows if r["codec"] == "nfcodec"]
    assert {r["codec_version"] for r in ours} == {__version__} and {r["size"] for r in rows} == {"32x24"}
    assert all(r["clip"] == SYNTHETIC.name and r["preset"] == "draft" and int(r["bytes"]) > 0 for r in ours)
    assert all(r["codec_version"].startswith("x26") for r in rows if r["codec"] != "nfcodec")
    again = CliRunner().invoke(cli, args + ["--compare", __version__])
    assert again.exit_code == 0, again.output
    assert f"BD-rate of nfcodec against nfcodec {__version__}" in again.output
    assert len(list(csv.DictReader(open(table)))) == 12  # appended, the header once
    assert read_table(str(table), SYNTHETIC.name, version=__version__)[0].codec == "nfcodec"
    drawn = CliRunner().invoke(cli, ["bench", "plot", str(table), "--clip", SYNTHETIC.name,
                                     "--png", str(tmp_path / "rd.png")])
    assert drawn.exit_code == 0, drawn.output
    assert f"BD-rate of nfcodec {__version__} against libx264" in drawn.output


def test_plot_colours_are_distinct_and_fixed_for_the_references():
    codecs = ["nfcodec 0.9.6", *(f"nfcodec 0.{k}" for k in range(9)), "libx264", "libx265"]
    chosen = colours(codecs, current="nfcodec 0.9.6")
    assert chosen["libx264"] == "tab:blue" and chosen["libx265"] == "tab:green"
    assert chosen["nfcodec 0.9.6"] == "tab:red" and len(set(chosen.values())) >= len(OTHER_COLOURS) + 3


def test_bench_paper_runs_its_tables(tmp_path):
    args = ["bench", "paper", str(SYNTHETIC), "--pair", "0,12", "--network", "draft", "--steps", "5",
            "--preset", "draft", "--frames", "3", "--video-ranks", "1,2", "--json", str(tmp_path / "paper.json")]
    result = CliRunner().invoke(cli, args)
    assert result.exit_code == 0, result.output
    figures = json.load(open(tmp_path / "paper.json"))
    methods = [row["method"] for row in figures["rows"]]
    assert methods[:2] == ["base on B", "LoRA r=1"] and "full fine-tuning" in methods and "SVD of FT r=64" in methods
    full = next(r for r in figures["rows"] if r["method"] == "full fine-tuning")
    assert full["percent_of_full"] == 100.0
    assert [run["rank"] for run in figures["video"]] == [1, 2] and figures["video"][0]["frames"] == 3


def test_bench_speed_reports_against_the_ceiling(tmp_path, monkeypatch):
    for name in ("draft", "default"):  # what is measured, not how well it fits: short fits
        monkeypatch.setitem(PRESETS, name, with_iterations(PRESETS[name], 30, 4))
    args = ["bench", "speed", "--clip", str(SYNTHETIC), "--long-clip", str(SYNTHETIC), "--presets", "draft",
            "--frames", "2", "--skip-race", "--device", "cpu", "--native", str(SYNTHETIC),
            "--native", f"{SYNTHETIC}@32x", "--native-frames", "2", "--json", str(tmp_path / "speed.json")]
    result = CliRunner().invoke(cli, args)
    assert result.exit_code == 0, result.output
    figures = json.load(open(tmp_path / "speed.json"))
    assert figures["ceiling_gflops"] > 0 and figures["device"].startswith("CPU")
    assert figures["nfcodec"] == __version__ and len(figures["date"]) == 10  # what measured them, and when
    draft = figures["presets"]["draft"]
    assert draft["decode"]["frames"] == 24 and draft["decode"]["fps"] > 0
    assert 0 < draft["encode"]["pframe_gflops"] < 2 * figures["ceiling_gflops"]
    assert figures["seek"]["frames"] == 24 and figures["seek"]["seek_last_s"] > 0
    native, resized = figures["native"]  # the clip at its own size, then resized as --size does (the aspect kept)
    assert (native["width"], native["height"], native["frames"]) == (64, 48, 2)
    assert (resized["width"], resized["height"]) == (32, 24)
    assert native["estimate_s"] > 0 and native["iframe_s"] > 0 and native["psnr"] > 20


def test_the_fits_flops_count_the_pixels_an_iteration_sees():
    """Past 2^16 pixels a default fit trains on a batch: its GFLOP/s count the batch, not the frame."""
    from nfcodec.bench.speed import _pixels_an_iteration

    fits = PRESETS["default"]
    assert _pixels_an_iteration(fits.iframe, 128 * 72) == 128 * 72
    assert _pixels_an_iteration(fits.iframe, 640 * 360) == _pixels_an_iteration(fits.pframe, 640 * 360) == 1 << 16


def test_training_race_states_a_psnr_both_loops_are_timed_to():
    from nfcodec.bench.speed import training_race
    from nfcodec.encoder import PRESETS

    race = training_race(str(SYNTHETIC), PRESETS["draft"], 2, "cpu", base_steps=20, cap_ratio=2.0)
    assert race["ours_psnr"] >= race["goal_psnr"] and race["pixels"] == 64 * 48
    assert race["paper_s"] > 0 and race["speedup"] == pytest.approx(race["paper_s"] / race["ours_s"])


def test_a_release_s_curve_in_the_table_is_its_last_commit_s_run(tmp_path):
    """Of a release measured at two commits, the table gives the second run's points alone, the
    last row of a setting measured twice in it; another release's points are its own."""
    table = tmp_path / "rd.csv"
    rows = [("0.9", "aaa", "l1e-3", 100), ("1.0", "bbb", "l1e-3", 200), ("1.0", "bbb", "r16:l1e-4", 300),
            ("1.0", "ccc", "l1e-3", 210), ("1.0", "ccc", "l1e-4", 250), ("1.0", "ccc", "l1e-4", 260)]
    with open(table, "w", newline="") as file:
        writer = csv.DictWriter(file, fieldnames=FIELDS)
        writer.writeheader()
        for version, commit, setting, size in rows:
            writer.writerow({field: "" for field in FIELDS} | {
                "clip": "c.mp4", "codec": "nfcodec", "codec_version": version, "commit": commit, "setting": setting,
                "frames": 1, "bytes": size, "psnr_mean": 30.0, "psnr_min": 30.0, "seconds": 1.0})
    current = {p.setting: p.bytes_total for p in read_table(str(table), "c.mp4", version="1.0")}
    assert current == {"l1e-3": 210, "l1e-4": 260}
    assert [p.bytes_total for p in read_table(str(table), "c.mp4", version="0.9")] == [100]

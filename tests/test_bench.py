"""The benchmarks' quick modes run, verify their own results and write JSON: they cannot
rot unnoticed. (Speed targets are checked by the benchmarks themselves, not here.)"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from gavatar_cl.app.demo import QUICK

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def report():
    """bench/report.py (and the bench/tables.py it imports), as the scripts see them."""
    sys.path.insert(0, str(ROOT / "bench"))
    try:
        import report
        yield report
    finally:
        sys.path.remove(str(ROOT / "bench"))


def _run(script: str, out: Path, *extra: str) -> dict:
    res = subprocess.run([sys.executable, str(ROOT / "bench" / script), "--quick", "--json",
                          str(out), *extra], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    assert "device" in res.stdout.lower()
    return json.loads(out.read_text())


def _rows_in_readme(section: list[str], n: int) -> None:
    """A README section rendered from a quick run's JSON holds a table of ``n`` rows."""
    table = [ln for ln in section if ln.startswith("|")]
    assert len(table) == n + 2 and set(table[1]) == set("|-")
    assert all(ln.count("|") == table[0].count("|") for ln in table)


def test_table_renders_text_and_markdown(report):
    """One spec: the same cells in the terminal and in Markdown, each rendering's own
    columns, short terminal headers, missing values as "-", ready-made (skipped) rows."""
    from tables import Col, Raw, Table

    t = Table([Col("name", "name", left=True), Col("time ms", "t.ms", "{:.1f}", "ms"),
               Col("note", "note", only="markdown"), Col("runs", "runs", only="text")],
              rows=lambda d: d["rows"] + [Raw(["c", "skipped: too big"])], note="(medians)")
    doc = {"rows": [{"name": "a", "t": {"ms": 12.345}, "note": "x", "runs": 3},
                    {"name": "bb", "t": {}, "note": "y", "runs": 10}]}
    assert t.markdown(doc) == ["| name | time ms | note |", "|---|---|---|",
                               "| a | 12.3 | x |", "| bb | - | y |",
                               "| c | skipped: too big | |"]
    assert t.text(doc).split("\n") == ["name   ms runs", "a    12.3    3", "bb      -   10",
                                        "c    skipped: too big", "(medians)"]


def test_readme_block_is_the_results(report):
    """The README's benchmark section is what bench/report.py makes of bench/results/."""
    parts = report.readme_parts((ROOT / "README.md").read_text())
    assert parts is not None, "README.md lacks the bench markers"
    assert parts[1] == report.block(), "README out of date: run python bench/report.py"


def test_fps_quick(tmp_path, report):
    d = _run("fps.py", tmp_path / "fps.json")
    _rows_in_readme(report.fps_section(d), 6)
    assert {(r["scene"], r["backend"]) for r in d["results"]} == {
        (s, b) for s in ("avatar", "general", "gaussianavatar") for b in ("opencl", "torch")}
    # GaussianAvatar's call pattern: the drop-in's choice renders what the generic kernels do
    dv = next(r for r in d["results"] if r["scene"] == "gaussianavatar"
              and r["backend"] == "opencl")["dropin_vs_generic_ms"]
    assert dv["forward"]["bitwise_equal_image"] and dv["forward_backward"]["bitwise_equal_image"]
    for r in d["results"]:
        assert r["forward"]["fps"] > 0 and r["forward_backward"]["fps"] > 0
        # float32 against float64: discontinuity flips (depth order, 1/255) stay rare
        assert r["error_vs_float64_reference"]["psnr_db"] > 50
        if r["backend"] == "opencl":
            # tensors from another device: the inputs cross once, results and gradients
            # back; one by one the stages also pass their intermediates back and forth
            sb = r["staged_bytes_per_frame"]
            for mode in ("forward", "forward_backward"):
                once, each = sb[mode]["rasterize_gaussians"], sb[mode]["stage_by_stage"]
                assert 0 < once["to_host"] < each["to_host"], (r["scene"], mode)
                assert 0 < once["to_device"] <= each["to_device"], (r["scene"], mode)
    assert d["environment"]["opencl_device"]


@pytest.mark.parametrize("script", ["sort.py", "skin.py", "ssim.py"])
def test_other_benchmarks_quick(tmp_path, script, report):
    d = _run(script, tmp_path / "out.json")
    assert d["results"]
    section = {"sort.py": report.sort_section, "skin.py": report.skin_section,
               "ssim.py": report.ssim_section}[script]
    _rows_in_readme(section(d), len(d["results"]))
    if script == "sort.py":
        assert all(r["correct"] for r in d["results"].values())
    if script == "ssim.py":
        assert d["matches_torch"]


def test_peak_quick(tmp_path, report):
    """Device peak and the roofline of the rasterizer's kernels (bench/peak.py)."""
    d = _run("peak.py", tmp_path / "peak.json")
    _rows_in_readme(report.peak_section(d), len(d["roofline"]["kernels"]))
    peak = d["peak"]
    # plausible for anything from a small CPU to a large GPU
    assert 0.5 < peak["fma"]["gflops"] < 2e5
    assert 0.1 < peak["bandwidth"]["gbs"] < 2e4
    rows = d["roofline"]["kernels"]
    assert {"project", "bin", "sort", "blend fwd", "blend bwd"} <= set(rows)
    for name, r in rows.items():
        assert r["ms"] > 0 and r["flops"] > 0 and r["bytes"] > 0 and r["model"], name
        assert r["bound"] in ("compute", "memory")
        assert 0 < r["fraction_of_peak_flops"] <= 1.5, name
        assert r["fraction_of_roofline"] > 0, name
        if not r["fits_in_cache"]:  # in cache, a kernel may pass the DRAM bandwidth
            assert r["fraction_of_roofline"] <= 1.5, name
    for name in ("blend fwd", "blend bwd"):  # the dominant kernels: well-defined fractions
        assert 0 < rows[name]["fraction_of_roofline"] <= 1.5, name


def test_stress_quick(tmp_path, report):
    """Large-ish scenes render and back-propagate with no non-finite value (bench/stress.py)."""
    # A budget that a loaded machine cannot exhaust: the grid is what this test checks.
    d = _run("stress.py", tmp_path / "stress.json", "--budget", "250")
    _rows_in_readme(report.stress_section(d), len(d["results"]) + len(d["skipped"]))
    assert d["passed"] and d["nonfinite_total"] == 0
    assert {(r["n"], r["size"]) for r in d["results"]} == {
        (n, s) for n in (10_000, 50_000) for s in (256, 512)}
    for r in d["results"]:
        assert r["nonfinite_total"] == 0 and all(v == 0 for v in r["nonfinite"].values())
        assert {"image", "means3D", "means2D", "scales", "rotations", "opacities",
                "shs"} <= set(r["nonfinite"])
        assert r["forward_ms"] > 0 and r["forward_backward_ms"] > 0
        assert r["num_intersections"] > 0 and r["peak_rss_mb"] > 0
    assert d["linearity"]


def test_fps_avatar_animation_quick(tmp_path, report):
    """A trained avatar's animation FPS, both stages and backends (bench/fps.py --quick)."""
    d = _run("fps.py", tmp_path / "fps.json", "--parts", "avatar")
    _rows_in_readme(report.avatar_animation_section(d), 4)
    a = d["avatar_animation"]
    assert a["source"] in ("built a short run", "cached short run") and a["note"]
    assert {(r["stage"], r["backend"], r["size"]) for r in a["results"]} == {
        (s, b, 256) for s in (1, 2) for b in ("opencl", "torch")}
    for r in a["results"]:
        assert r["fps"] > 0 and r["frames"] >= 1
        assert set(r["breakdown_ms"]) == {"network", "skinning", "project", "bin", "sort",
                                          "blend"}
        assert r["max_abs_vs_model_render"] < 1e-4  # the timed frame is render()'s frame
        if r["backend"] == "opencl":
            assert r["breakdown_ms"]["sort"] is not None
    s1 = [r for r in a["results"] if r["stage"] == 1]
    assert all(r["decode_once_ms"] > 0 for r in s1)


def test_train_time_quick(tmp_path, report):
    """Per-iteration phases, the paper-schedule projection and the PSNR curve (toy)."""
    d = _run("train_time.py", tmp_path / "tt.json", "--plot", str(tmp_path / "tt.png"))
    _rows_in_readme(report.train_time_section(d), 4)
    assert {(p["stage"], p["backend"]) for p in d["phases"]} == {
        (s, b) for s in (1, 2) for b in ("opencl", "torch")}
    for p in d["phases"]:
        assert set(p["phases_s"]) == set(d["phase_keys"])
        assert {"data", "network", "skinning", "rasterize", "loss", "backward",
                "optimizer"} <= set(p["phases_s"])
        assert p["phases_s"]["total"] > 0
    for be in ("opencl", "torch"):
        assert d["projection"][be]["total_minutes"] > 0
    assert d["paper_schedule"]["assumptions"] and d["paper_minutes"] == 30
    c = d["psnr_curve"]
    assert len(c["test_points"]) >= 2 and all(q["test_psnr"] > 5 for q in c["test_points"])
    assert (tmp_path / "tt.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_pareto_quick(tmp_path, report):
    """Speed against error over model configurations (bench/pareto.py --quick)."""
    import math

    png = tmp_path / "pareto.png"
    d = _run("pareto.py", tmp_path / "pareto.json", "--png", str(png), "--workdir",
             str(tmp_path / "runs"))
    rows = d["results"]
    assert len(rows) >= 2 and "demo" in {r["name"] for r in rows}
    _rows_in_readme(report.pareto_section(d), len(rows))
    assert d["protocol"]["iterations"] > 0 and not d["protocol"]["motion_refinement"]
    for r in rows:
        assert r["fps"] > 0 and r["s_per_iter"] > 0 and r["budget_s"] > 0, r["name"]
        assert r["iterations"] == d["protocol"]["iterations"], r["name"]
        assert math.isfinite(r["test_psnr"]) and math.isfinite(r["novel_pose_psnr"]), r["name"]
        assert r["animation"]["images_finite"], r["name"]
    by = {r["name"]: r for r in rows}
    for front, key, sign in (("fps_vs_test_psnr", "fps", 1),
                             ("train_time_vs_test_psnr", "budget_s", -1)):
        names = d["fronts"][front]
        assert names and set(names) <= set(by), front
        pts = {n: (sign * by[n][key], by[n]["test_psnr"]) for n in by}
        for n in names:  # no configuration dominates a front member
            assert not any(q[0] >= pts[n][0] and q[1] >= pts[n][1] and q != pts[n]
                           for m, q in pts.items() if m != n), (front, n)
        for n in set(by) - set(names):  # and every other one is dominated
            assert any(q[0] >= pts[n][0] and q[1] >= pts[n][1] and q != pts[n]
                       for q in pts.values()), (front, n)
    assert png.is_file() and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_pareto_time_budget_quick(tmp_path, report):
    """bench/pareto.py --time-budget: the `budget` row is the plan gavatar train
    --time-budget makes for the subject, every row trains for the same wall time (its
    schedule sized to it) and is scored at the subject's size, renders enlarged."""
    sys.path.insert(0, str(ROOT / "bench"))
    try:
        from pareto import _base, model_config
    finally:
        sys.path.remove(str(ROOT / "bench"))
    from gavatar_cl.app.train import budget_configs
    from gavatar_cl.train.stage1 import TrainConfig
    from gavatar_cl.train.stage2 import Stage2Config

    d = _run("pareto.py", tmp_path / "pareto_budget.json", "--time-budget", "0.05",
             "--png", str(tmp_path / "pb.png"), "--workdir", str(tmp_path / "runs"))
    rows = {r["name"]: r for r in d["results"]}
    assert d["mode"] == "time_budget" and d["results"][0]["name"] == "budget"
    assert set(rows) == {"budget", "demo", "img32"}
    tc, mc, _, plan = budget_configs(d["data"]["path"], 0.05, TrainConfig(),
                                     model_config(_base(True)), Stage2Config(),
                                     log=lambda m: None)
    b = rows["budget"]["config"]
    assert (b["image_size"], b["query_res"]) == (plan.image_size, plan.query_res)
    assert d["time_budget"]["plan"]["query_res"] == plan.query_res
    assert {k: v for k, v in b.items() if k not in ("image_size", "query_res")} == \
        {k: v for k, v in _base(True).items() if k not in ("image_size", "query_res")}
    native = d["protocol"]["score_size"]
    assert native == 64 and rows["img32"]["config"]["image_size"] == 32
    assert d["protocol"]["time_limit_s"] == pytest.approx(3.0)
    for name, r in rows.items():
        twin = r.get("same_as")
        if twin:  # the plan's point among the fixed ones: one training, the same numbers
            assert rows[twin]["config"] == r["config"] and rows[twin]["run"] == r["run"]
        for split in ("test", "novel_pose"):
            assert r["eval"][split]["size"] == native, (name, split)
            assert r["eval"][split]["box"]["psnr"] > 0, (name, split)
        assert 1 <= r["iterations"] <= r["total_iterations"] == r["epochs"] * 8, name
        assert r["fps"] > 0, name
    _rows_in_readme(report.pareto_hard_section(d), len(rows))


def test_viewer_quick(tmp_path):
    """bench/viewer.py: the page's own FPS readout in headless Chromium, per stage."""
    import os

    from tests.browser import APT_PACKAGES, chromium_paths

    if chromium_paths() is None and not os.environ.get("CI"):
        pytest.skip(f"Chromium is not installed (apt-get install {' '.join(APT_PACKAGES)})")
    d = _run("viewer.py", tmp_path / "viewer.json", "--seconds", "2", "--warmup", "0.5")
    assert [r["stage"] for r in d["results"]] == [1, 2]
    for r in d["results"]:
        assert r["frames_shown"] > 0 and r["fps_readout_median"] > 0 and r["size"] == 128
        assert r["server_ms_median"]["server"] > 0
    assert d["server_exit_status"] == 0 and (tmp_path / "viewer.png").is_file()
    assert d["environment"]["browser"].startswith("Chromium")


def test_own_data_quick(tmp_path):
    """The SMPL path against the Anny layout, a noisy background against white (toy)."""
    d = _run("own_data.py", tmp_path / "own.json")
    runs = d["runs"]
    assert set(runs) == {"anny_layout", "smpl_gaussianavatar_layout", "smpl_noisy_background"}
    assert all(r["mask"] == "binary" and 5 < r["test_psnr"] < 60 for r in runs.values())
    assert d["options"]["iterations"] == 12 and isinstance(d["met"]["layout"], bool)
    # One rendered subject in two layouts: the same frames and the same avatar but for
    # float round-off in a world rotated by the axes change, which training amplifies
    # (hundredths of a dB at 12 iterations, a tenth at 48): well inside the 1 dB.
    assert abs(d["psnr_smpl_minus_anny_db"]) < 0.5


def test_decode_need_quick(tmp_path):
    """bench/decode_need.py: every Gaussian is seen, culled or occluded; only the colour head
    of the unseen can be skipped exactly."""
    d = _run("decode_need.py", tmp_path / "dn.json")
    assert d["frames"]
    for f in d["frames"]:
        assert f["seen"] + f["culled"] + f["on_screen_unseen"] == f["gaussians"] == \
            d["num_gaussians"]
        assert f["seen"] > 0
    macs = d["decoder_macs"]
    assert 0 <= d["skippable_macs"] <= d["unseen_share"] * macs["head_color"] + 1e-6
    assert 0 <= d["skippable_share"] < macs["head_color"] / sum(macs.values())
    assert 0 <= d["unsampled_feature_pixels"] < 1


def test_train_ab_quick(tmp_path):
    """bench/train_ab.py: variants in their own processes, their settings applied (the
    package's own OpenMP wait policy unless the variant sets one), each the checkout's own
    QUICK model unless a model option is given."""
    d = _run("train_ab.py", tmp_path / "ab.json", "--variant", "this=.", "--variant",
             "spin=.,OMP_WAIT_POLICY=ACTIVE", "--variant", "k3=.,model.conv_kernel=3")
    this, spin, k3 = d["variants"]
    assert this["omp_wait_policy"] == os.environ.get("OMP_WAIT_POLICY", "PASSIVE")
    assert spin["omp_wait_policy"] == "ACTIVE"
    assert this["model"]["conv_kernel"] == QUICK["conv_kernel"] != 3
    assert k3["model"] == {**this["model"], "conv_kernel": 3}
    for row in (this, spin, k3):
        for s in (1, 2):
            assert row[f"stage{s}_samples"] > 0 and row[f"stage{s}_ms"]["total"] > 0
    assert this["stage1_ratio"] == 1.0


def test_ablation_quick(tmp_path, report):
    """bench/ablation.py --quick: every row trained and scored (test with refined poses,
    novel poses with the true ones, frame and box), the targets computed, the plot."""
    png = tmp_path / "ablation.png"
    d = _run("ablation.py", tmp_path / "ablation.json", "--png", str(png), "--workdir",
             str(tmp_path / "runs"), "--refine-iters", "2")
    rows = d["rows"]
    assert list(rows) == ["full", "no_stage2", "no_motion_refinement", "no_regularisers",
                          "true_poses"]
    _rows_in_readme(report.ablation_section(d), len(rows))
    assert d["subject"]["poses"] == "estimated"
    for name, r in rows.items():
        assert r["train_seconds"] > 0, name
        test, nov = r["scores"]["test"], r["scores"]["novel_pose"]
        for s in (test, nov):
            assert 5 < s["psnr"] < 60 and 5 < s["box"]["psnr"] < 60 and 0 < s["ssim"] <= 1
            assert s["box"]["mask"] == "true", name
        assert nov["poses"] == "true" and not nov["pose_refinement"]["ran"], name
        assert not r["scores"]["test_unrefined"]["pose_refinement"]["ran"], name
        if name == "true_poses":
            assert test["poses"] == "true" and not test["pose_refinement"]["ran"]
        else:
            assert test["pose_refinement"]["ran"] and test["pose_refinement"]["iterations"] == 2
            assert test["pose_refinement"]["loss_after"] <= test["pose_refinement"]["loss_before"]
    assert rows["no_stage2"]["stage"] == 1 and rows["full"]["stage"] == 2
    assert rows["no_stage2"]["train_seconds"] < rows["full"]["train_seconds"]
    assert rows["true_poses"]["pose_error"]["stored_deg"] < 1e-3
    err = rows["full"]["pose_error"]  # the stored poses are estimates (4 degrees RMS)
    assert err["stored_deg"] > 1.0 and 0 < err["joints"] <= 30 and err["stored_trans_cm"] > 0.5
    assert err["stored_vertex_cm"] > 0.5 and err["refined_vertex_cm"] > 0
    assert rows["no_motion_refinement"]["pose_error"]["refined_vertex_cm"] == pytest.approx(
        err["stored_vertex_cm"])  # nothing refined: the surface stays where it was
    assert d["motion_refinement"] == {"lr_pose": 5e-3, "w_pose_prior": 0.0, "refine_start": 0,
                                      "refine_depth": True, "refine_mean_zero": False,
                                      "refine_mean_zero_rotations": True,
                                      "refine_lr_decay": True, "refine_steps": 1,
                                      "refit_epoch": 0, "refit_iters": 20,
                                      "motion_knots": 0}  # the paper's unless asked
    t = d["targets"]["box"]
    assert t["motion_refinement_recovers_half"]["gap_db"] == pytest.approx(
        rows["true_poses"]["scores"]["novel_pose"]["box"]["psnr"]
        - rows["no_motion_refinement"]["scores"]["novel_pose"]["box"]["psnr"])
    assert isinstance(t["stage2_gains_1db"]["met"], bool)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_stage2_sweep_and_regions(tmp_path):
    """bench/stage2_sweep.py trains a stage-2 variant on a copy of a run's stage 1 (the run
    is left as it was) and scores it as the ablation does; bench/stage2_regions.py splits
    its novel-pose error by region (shares summing to one)."""
    from gavatar_cl.app.cli import main
    from gavatar_cl.avatar import AvatarConfig
    from gavatar_cl.train import train_stage1
    from gavatar_cl.train.stage1 import TrainConfig

    subj, base = tmp_path / "hard", tmp_path / "base"
    assert main(["synth", "--out", str(subj), "--preset", "hard", "--quiet", "--size", "64",
                 "--train", "4", "--test", "2", "--novel-pose", "2", "--novel-view", "0",
                 "--supersample", "1"]) == 0
    train_stage1(subj, base, TrainConfig(epochs=1, ckpt_every=0, pose_file="body_parms_true.npz"),
                 AvatarConfig(query_res=64, feat_channels=16, feat_res=32, mlp_width=32,
                              mlp_depth=3, mlp_skip=2, encoder_width=8, encoder_depth=2),
                 progress=False)
    before = sorted(p.name for p in base.iterdir())
    out = tmp_path / "sweep.json"
    cmd = [sys.executable, str(ROOT / "bench" / "stage2_sweep.py"), "--base", str(base),
           "--work", str(tmp_path / "work"), "--json", str(out), "--stage1", "--quiet",
           "--variant", "flat:epochs=1,lr_steps=0,w_pose_feature=1"]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    d = json.loads(out.read_text())
    assert sorted(p.name for p in base.iterdir()) == before  # the base run is not written
    v = d["variants"]["flat"]
    assert v["stage2"]["lr_steps"] is False and v["stage2"]["w_pose_feature"] == 1.0
    assert v["stage2_seconds"] > 0
    for s in (v["scores"], d["stage1"]["scores"]):
        assert 5 < s["novel_pose"]["psnr"] < 60 and s["novel_pose"]["poses"] == "true"
    out2 = tmp_path / "regions.json"
    res = subprocess.run([sys.executable, str(ROOT / "bench" / "stage2_regions.py"), "--run",
                          v["run"], "--json", str(out2), "--png", str(tmp_path / "r.png")],
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    r = json.loads(out2.read_text())["runs"][v["run"]]
    for st in ("stage1", "stage2"):
        assert sum(r[st][k]["error_share"] for k in ("background", "body", "skirt", "hair")) \
            == pytest.approx(1, abs=1e-6)
        assert r[st]["skirt"]["pixels_share"] > 0  # the hard subject's skirt is seen
    assert (tmp_path / "r.png").stat().st_size > 0


def test_precision_quick(tmp_path):
    """bench/precision.py: each precision's run trained and scored after both stages, the
    baseline's differences zero, "auto" resolved; a second call reads the runs back, and a
    folder holding other options is refused."""
    work = tmp_path / "runs"
    args = ("--workdir", str(work), "--precisions", "float32,bfloat16")
    d = _run("precision.py", tmp_path / "p.json", *args)
    f32, b16 = d["runs"]
    assert (f32["math"], f32["precision"]) == ("float32", "float32")
    assert b16["math"] == "bfloat16" and d["seeds"] == [0]
    for r in (f32, b16):
        assert not r["read_back"]
        for s in ("stage1", "stage2"):
            assert r[s]["iteration_ms"] > 0 and r[s]["train_s"] > 0
            assert {"test", "novel_pose"} <= set(r[s]["splits"])
            assert all(10 < v["psnr"] < 60 for v in r[s]["splits"].values())
    assert all(v == 0 for s in f32["vs_first"].values() for v in s.values())
    assert b16["vs_first"]["stage2"]["test"] == pytest.approx(
        b16["stage2"]["splits"]["test"]["psnr"] - f32["stage2"]["splits"]["test"]["psnr"])
    again = _run("precision.py", tmp_path / "p2.json", *args)
    assert all(r["read_back"] for r in again["runs"])
    assert [r["stage2"] for r in again["runs"]] == [f32["stage2"], b16["stage2"]]
    (work / "float32_s1").mkdir()
    (work / "float32_s1" / "config.json").write_text((work / "float32_s0" / "config.json")
                                                      .read_text())
    res = subprocess.run([sys.executable, str(ROOT / "bench" / "precision.py"), "--quick",
                          "--json", str(tmp_path / "p3.json"), "--seeds", "1", *args],
                         capture_output=True, text=True, timeout=300)
    assert res.returncode != 0 and "other options" in res.stderr

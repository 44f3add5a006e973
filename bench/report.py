"""Write the README's benchmark section from bench/results/*.json (nothing typed by hand).

    python bench/report.py            # rewrites the block between the README's markers
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results"
BEGIN, END = "<!-- bench:begin -->", "<!-- bench:end -->"


def _load(name: str) -> dict | None:
    p = RESULTS / f"{name}.json"
    return json.loads(p.read_text()) if p.is_file() else None


def fps_section(d: dict) -> list[str]:
    env = d["environment"]
    out = [f"`{d['command']}` ({env['date'][:10]}, {env['opencl_device'].split(' (')[0]}, "
           f"torch {env['torch']}):", "",
           "| scene | backend | forward FPS | fwd+bwd FPS | project ms | bin+sort ms | "
           "(of which sort) | blend ms | backward ms | peak RSS MB | PSNR vs float64 | max abs |",
           "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in d["results"]:
        f, fb, e = r["forward"], r["forward_backward"], r["error_vs_float64_reference"]
        out.append(f"| {r['scene']} | {r['backend']} | {f['fps']:.2f} | {fb['fps']:.2f} | "
                   f"{f['ms']['project']:.1f} | {f['ms']['bin+sort']:.1f} | {sort_ms(r)} | "
                   f"{f['ms']['blend']:.1f} | {fb['ms']['backward']:.1f} | "
                   f"{r['peak_rss_mb']:.0f} | {e['psnr_db']:.1f} dB | {e['max_abs']:.1e} |")
    out += ["", "Stage times are wall times per stage call; \"of which sort\" is the sort "
            "kernels' share of bin+sort (OpenCL profiling events). PSNR and max abs compare "
            "each float32 backend with the float64 reference; the few large differences are "
            "pixels where float32 rounding flips a discontinuity (two splats' depth order, "
            "the 1/255 cut), which both float32 backends show alike.", ""]
    for scene, s in d["summary"].items():
        ocl = next(r for r in d["results"] if r["scene"] == scene and r["backend"] == "opencl")
        out.append(f"- {scene}: OpenCL is {s['fwd_speedup_opencl_vs_torch']:.1f}x the "
                   f"reference forward and {s['fwd_bwd_speedup_opencl_vs_torch']:.1f}x "
                   f"forward+backward; forward {ocl['forward']['fps']:.1f} FPS against the "
                   f"paper's {d['paper_fps']:.0f} FPS (RTX 3090, whole avatar animation).")
        b = ocl.get("binning_ms_by_sort_mode")
        if b:
            out.append(f"- {scene}: bin+sort takes {b['depth_first']:.1f} ms with the default "
                       f"depth-first 32-bit keys, {b['key64']:.1f} ms with graphdeco's 64-bit "
                       "tile|depth keys (`sort_mode=\"key64\"`).")
    return out


def sort_ms(r: dict) -> str:
    k = r["forward"].get("kernel_ms", {})
    return f"{k['sort']:.1f}" if "sort" in k else "-"


def sort_section(d: dict) -> list[str]:
    out = [f"`python bench/sort.py` ({d['n']} pairs, {d['bits']}-bit keys, median of "
           f"{d['repeat']}):", "", "| sort | Mkeys/s | ms | vs torch.sort |", "|---|---|---|---|"]
    for name, r in d["results"].items():
        out.append(f"| {name} | {r['mkeys_per_s']:.1f} | {1e3 * r['median_s']:.1f} | "
                   f"{r['ratio_vs_torch']:.2f}x |")
    return out


def skin_section(d: dict) -> list[str]:
    p, r = d["problem"], d["results"]
    out = [f"`python bench/skin.py` ({p['points']} points x {p['k']} weights x batch "
           f"{p['batch']}, {p['joints']} joints):", "",
           "| backend | forward ms | fwd+bwd ms | fwd+bwd points/s |", "|---|---|---|---|"]
    for be in ("opencl", "torch"):
        out.append(f"| {be} | {1e3 * r[be]['forward_s']:.1f} | "
                   f"{1e3 * r[be]['forward_backward_s']:.1f} | "
                   f"{r[be]['forward_backward_points_per_s']:.2e} |")
    out += ["", f"OpenCL / reference: {d['speedup_forward']:.1f}x forward, "
            f"{d['speedup_forward_backward']:.1f}x forward+backward."]
    return out


def peak_section(d: dict) -> list[str]:
    env, pk, kr = d["environment"], d["peak"], d["roofline"]
    f, b = pk["fma"], pk["bandwidth"]
    sz = kr["sizes"]
    out = [f"`{d['command']}` ({env['date'][:10]}, {env['opencl_device'].split(' (')[0]}, "
           f"torch {env['torch']}): device peak {f['gflops']:.1f} GFLOP/s (float32 FMA, "
           f"best of vector widths and work-group sizes), {b['gbs']:.1f} GB/s (copy "
           f"{b['copy_gbs']:.1f}, read {b['read_gbs']:.1f}, {b['buffer_mb']:.0f} MB buffer); "
           f"ridge point {kr['ridge_flops_per_byte']:.1f} flop/byte. Avatar scene, "
           f"{kr['n']} Gaussians, {kr['size']}x{kr['size']} ({sz['M']} intersections, "
           f"{sz['Q']} pixel-splat pairs):", "",
           "| kernel | ms | GFLOP/s | GB/s | flop/byte | bound | % peak FLOP/s | % peak GB/s | "
           "% roofline |", "|---|---|---|---|---|---|---|---|---|"]
    for name, r in kr["kernels"].items():
        mark = " *" if r.get("fits_in_cache") else ""
        out.append(f"| {name} | {r['ms']:.2f} | {r['gflops']:.2f} | {r['gbs']:.2f} | "
                   f"{r['arithmetic_intensity']:.2f} | {r['bound']} | "
                   f"{100 * r['fraction_of_peak_flops']:.1f}% | "
                   f"{100 * r['fraction_of_peak_bw']:.1f}% | "
                   f"{100 * r['fraction_of_roofline']:.1f}%{mark} |")
    out += ["", "Flops and bytes are estimates from the problem sizes (the formula of each is "
            "`model` in bench/results/peak.json); integer work counts as operations. "
            "% roofline: achieved GFLOP/s over min(peak, intensity x bandwidth). *: the "
            "kernel's bytes fit in the device's reported cache, so it can pass the DRAM "
            "bandwidth."]
    return out


def stress_section(d: dict) -> list[str]:
    env = d["environment"]
    out = [f"`{d['command']}` ({env['date'][:10]}, {env['opencl_device'].split(' (')[0]}, "
           f"torch {env['torch']}; general scene, SH-3, median of {d['repeat']}):", "",
           "| Gaussians | size | forward ms | fwd+bwd ms | intersections | peak RSS MB | "
           "fwd+bwd ns/Gaussian | fwd+bwd ns/pixel | non-finite |",
           "|---|---|---|---|---|---|---|---|---|"]
    for r in d["results"]:
        out.append(f"| {r['n']} | {r['size']} | {r['forward_ms']:.1f} | "
                   f"{r['forward_backward_ms']:.1f} | {r['num_intersections']} | "
                   f"{r['peak_rss_mb']:.0f} | {1e6 * r['forward_backward_ms'] / r['n']:.1f} | "
                   f"{1e6 * r['forward_backward_ms'] / r['pixels']:.1f} | "
                   f"{r['nonfinite_total']} |")
    for s in d.get("skipped", []):
        out.append(f"| {s['n']} | {s['size']} | skipped: {s['reason']} | | | | | | |")
    out += [""] + [f"- {k['statement']}" for k in d["linearity"].values()]
    out.append(f"- Non-finite values in the images and every gradient: "
               f"{d['nonfinite_total']} ({'pass' if d['passed'] else 'FAIL'}).")
    return out


def avatar_animation_section(d: dict) -> list[str]:
    """fps.json's ``avatar_animation``: a trained avatar's end-to-end animation FPS."""
    a, env = d["avatar_animation"], d["environment"]
    keys = a["breakdown_keys"]
    out = [f"Avatar animation, `{d['command']}` ({env['date'][:10]}, "
           f"{env['opencl_device'].split(' (')[0]}, torch {env['torch']}; {a['source']}, "
           f"motion `{a['motion']}`):", "",
           "| stage | backend | size | FPS | ms/frame | " + " | ".join(f"{k} ms" for k in keys)
           + " | frames | vs paper |", "|---" * (6 + len(keys)) + "|---|"]
    for r in a["results"]:
        b = r["breakdown_ms"]
        cells = " | ".join("-" if b[k] is None else f"{b[k]:.1f}" for k in keys)
        out.append(f"| {r['stage']} | {r['backend']} | {r['size']} | {r['fps']:.2f} | "
                   f"{r['ms_per_frame']:.1f} | {cells} | {r['frames']} | "
                   f"{r['fps'] / a['paper_fps']:.2f}x |")
    n = a["results"][0]["num_gaussians"] if a["results"] else 0
    out += ["", f"{n} Gaussians; the paper: {a['paper_fps']:.0f} FPS (RTX 3090). Stage 1 "
            "decodes its pose-independent attributes once and reuses them (network ~0 per "
            "frame); stage 2 runs the pose encoder and decoder every frame. Wall time per "
            "stage, medians after warm-up; sort is the sort kernels' share of binning "
            "(OpenCL profiling events; the torch reference's sort is inside bin)."]
    if a.get("note"):
        out.append(f"The avatar: {a['note']}")
    return out


def train_time_section(d: dict) -> list[str]:
    """train_time.json: per-iteration phases, the paper schedule's projection, the curve."""
    env, keys = d["environment"], d["phase_keys"]
    out = [f"`{d['command']}` ({env['date'][:10]}, {env['opencl_device'].split(' (')[0]}, "
           f"torch {env['torch']}; {d['setup']['source']}, {d['setup']['image_size']} px):",
           "", "| stage | backend | " + " | ".join(f"{k} ms" for k in keys) + " |",
           "|---|---" + "|---" * len(keys) + "|"]
    for p in d["phases"]:
        out.append(f"| {p['stage']} | {p['backend']} | "
                   + " | ".join(f"{1e3 * p['phases_s'][k]:.1f}" for k in keys) + " |")
    s = d["paper_schedule"]
    out += ["", f"Per iteration at batch 1, medians after warm-up. The paper's schedule "
            f"({s['stage1_epochs']} + {s['stage2_epochs']} epochs x {s['train_frames']} "
            f"frames) projected from these times:", ""]
    for be, pr in d["projection"].items():
        out.append(f"- {be}: {pr['stage1_minutes']:.0f} + {pr['stage2_minutes']:.0f} = "
                   f"{pr['total_minutes']:.0f} min, {pr['vs_paper']:.0f}x the paper's "
                   f"{d['paper_minutes']:.0f} min.")
    for be, pr in d.get("projection_from_curve_run", {}).items():
        out.append(f"- {be}, from the longer (PSNR-curve) run's own per-iteration record "
                   f"(a cross-check on this noisy machine): {pr['total_minutes']:.0f} min, "
                   f"{pr['vs_paper']:.0f}x.")
    out += ["", "Assumptions: " + "; ".join(s["assumptions"]) + "."]
    pts = d["psnr_curve"]["test_points"]
    if pts:
        out += ["", "Test PSNR against training time (" + d["psnr_curve"]["source"] + "): "
                + ", ".join(f"stage {q['stage']} {q['minutes']:.2f} min {q['test_psnr']:.2f} dB"
                            for q in pts) + f". Plot: `bench/results/{Path(d['plot']).name}`."]
    return out


def pareto_section(d: dict) -> list[str]:
    """pareto.json: speed against error over model configurations, one axis at a time."""
    env, pr, fr = d["environment"], d["protocol"], d["fronts"]
    out = [f"`{d['command']}` ({env['date'][:10]}, {env['opencl_device'].split(' (')[0]}, "
           f"torch {env['torch']}; {d['data']['source']}; stage 1 only, {pr['iterations']} "
           "iterations per configuration, motion refinement off):", "",
           "| config | axis | UV | image | MLP | channels | kernel | Gaussians | s/iter | "
           "budget s | FPS | test PSNR | novel-pose PSNR | front |",
           "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in d["results"]:
        c = r["config"]
        mark = ("F" if r["name"] in fr["fps_vs_test_psnr"] else "") + \
               ("T" if r["name"] in fr["train_time_vs_test_psnr"] else "")
        novel = "-" if r["novel_pose_psnr"] is None else f"{r['novel_pose_psnr']:.2f}"
        out.append(f"| {r['name']} | {r['axis']} | {c['query_res']} | {c['image_size']} | "
                   f"{c['mlp_depth']}x{c['mlp_width']} | {c['feat_channels']} | "
                   f"{r['variant']} | {r['num_gaussians']} | {r['s_per_iter']:.3f} | "
                   f"{r['budget_s']:.1f} | {r['fps']:.2f} | {r['test_psnr']:.2f} | {novel} | "
                   f"{mark or '-'} |")
    out += ["", f"Pareto front, FPS against test PSNR (F): {', '.join(fr['fps_vs_test_psnr'])}; "
            f"training time against test PSNR (T): "
            f"{', '.join(fr['train_time_vs_test_psnr'])}. FPS: {pr['fps']}. PSNR: "
            f"{pr['psnr']}. A short budget: the PSNRs compare the configurations early in "
            f"training, not trained avatars. Plot: `bench/results/{Path(d['plot']).name}`."]
    return out


def demo_section(d: dict) -> list[str]:
    """demo.json: the report.json of a ``gavatar demo`` run, copied into bench/results."""
    m, st, tt = d["metrics"], d["steps_seconds"], d["training_seconds"]
    out = [f"`gavatar demo` ({d['date'][:10]}, {d['device'].split(' (')[0]}, backend "
           f"{d['backend']}; {d['gaussians']} Gaussians, "
           + ", ".join(f"{k} {v}" for k, v in d["schedule"].items()) + "):", "",
           "| split | stage 1 PSNR | stage 1 SSIM | stage 2 PSNR | stage 2 SSIM |",
           "|---|---|---|---|---|"]
    order = ("test", "novel_pose", "novel_view")  # the JSON's keys are sorted
    for split in sorted(m["1"], key=lambda k: order.index(k) if k in order else len(order)):
        a, b = m["1"][split], m["2"][split]
        out.append(f"| {split} ({a['frames']} frames) | {a['psnr']:.2f} dB | {a['ssim']:.4f} | "
                   f"{b['psnr']:.2f} dB | {b['ssim']:.4f} |")
    anim = d["animation"]
    out += ["", f"Training: stage 1 {tt['1'] / 60:.1f} min ({d['iterations']['1']} iterations), "
            f"stage 2 {tt['2'] / 60:.1f} min ({d['iterations']['2']}). Whole demo "
            f"{st['total'] / 60:.1f} min (" + ", ".join(
                f"{k} {v / 60:.1f}" for k, v in st.items() if k != "total")
            + f" min) against the target of {d['target']['minutes']} min and "
            f"{d['target']['test_psnr_db']} dB test PSNR (the paper: about 30 min on a GPU). "
            f"Animation at {anim['stage1']['size'][0]}x{anim['stage1']['size'][1]}: stage 1 "
            f"{anim['stage1']['fps_warm']:.1f} FPS, stage 2 {anim['stage2']['fps_warm']:.1f} FPS "
            f"(the paper: 35 FPS on an RTX 3090). LPIPS {d['lpips']}."]
    return out


def main() -> int:
    parts = []
    d = _load("demo")
    if d:
        parts += demo_section(d) + [""]
    for name, fn in (("fps", fps_section), ("sort", sort_section), ("skin", skin_section)):
        d = _load(name)
        parts += (fn(d) if d else [f"(no bench/results/{name}.json yet)"]) + [""]
    for name, fn in (("peak", peak_section), ("stress", stress_section)):
        d = _load(name)  # newer benchmarks: no section at all until their JSON exists
        if d:
            parts += fn(d) + [""]
    d = _load("fps")  # the trained avatar's animation (fps.json's newer section)
    if d and d.get("avatar_animation"):
        parts += avatar_animation_section(d) + [""]
    d = _load("train_time")
    if d:
        parts += train_time_section(d) + [""]
    d = _load("pareto")
    if d:
        parts += pareto_section(d) + [""]
    readme = ROOT / "README.md"
    text = readme.read_text()
    if BEGIN not in text or END not in text:
        print(f"README.md lacks the markers {BEGIN} ... {END}", file=sys.stderr)
        return 1
    head, rest = text.split(BEGIN, 1)
    _, tail = rest.split(END, 1)
    readme.write_text(head + BEGIN + "\n" + "\n".join(parts).rstrip() + "\n" + END + tail)
    print("updated README.md")
    return 0


if __name__ == "__main__":
    sys.exit(main())

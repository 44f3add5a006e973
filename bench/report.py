"""Write the README's benchmark section from bench/results/*.json (nothing typed by hand).

    python bench/report.py            # rewrites the block between the README's markers
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import tables

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results"
BEGIN, END = "<!-- bench:begin -->", "<!-- bench:end -->"


def _load(name: str) -> dict | None:
    p = RESULTS / f"{name}.json"
    return json.loads(p.read_text()) if p.is_file() else None


def _made(d: dict, extra: str = "") -> str:
    """Where a result came from: `COMMAND` (date, device, torch version[; extra])."""
    env = d["environment"]
    return (f"`{d['command']}` ({env['date'][:10]}, {env['opencl_device'].split(' (')[0]}, "
            f"torch {env['torch']}{extra})")


def fps_section(d: dict) -> list[str]:
    out = [_made(d) + ":", ""] + tables.FPS.markdown(d)
    out += ["", "Stage times are wall times per stage call; \"of which sort\" is the sort "
            "kernels' share of bin+sort (OpenCL profiling events). PSNR and max abs compare "
            "each float32 backend with the float64 reference; the few large differences are "
            "pixels where float32 rounding flips a discontinuity (two splats' depth order, "
            "the 1/255 cut), which both float32 backends show alike.", ""]
    for scene, s in d["summary"].items():
        ocl = next(r for r in d["results"] if r["scene"] == scene and r["backend"] == "opencl")
        if "fwd_speedup_opencl_vs_torch" in s:
            out.append(f"- {scene}: OpenCL is {s['fwd_speedup_opencl_vs_torch']:.1f}x the "
                       f"reference forward and {s['fwd_bwd_speedup_opencl_vs_torch']:.1f}x "
                       f"forward+backward; forward {ocl['forward']['fps']:.1f} FPS against the "
                       f"paper's {d['paper_fps']:.0f} FPS (RTX 3090, whole avatar animation).")
        dv = s.get("dropin_vs_generic_ms")
        if dv:
            f, fb = dv["forward"], dv["forward_backward"]
            out.append(f"- {scene}: the drop-in's own variant choice against the generic "
                       f"kernels on the same inputs (interleaved): forward {f['dropin']:.1f} vs "
                       f"{f['generic']:.1f} ms, forward+backward {fb['dropin']:.1f} vs "
                       f"{fb['generic']:.1f} ms (generic {fb['generic_over_dropin']:.2f}x), "
                       "images bit for bit equal.")
        b = ocl.get("binning_ms_by_sort_mode")
        if b:
            out.append(f"- {scene}: bin+sort takes {b['depth_first']:.1f} ms with the default "
                       f"depth-first 32-bit keys, {b['key64']:.1f} ms with graphdeco's 64-bit "
                       "tile|depth keys (`sort_mode=\"key64\"`).")
    return out


def sort_section(d: dict) -> list[str]:
    sizes = d.get("sizes", [d["n"]])
    load = d.get("load_average")
    out = [f"`python bench/sort.py` ({' and '.join(map(str, sizes))} pairs, {d['bits']}-bit "
           f"keys, median of {d['repeat']}"
           + (f"; load average {load[0]:.2f}" if load else "") + "):", ""]
    out += tables.SORT.markdown(d)
    layouts = d.get("layouts") or ({str(d["n"]): d["layout"]} if "layout" in d else {})
    for i, (n, lay) in enumerate(layouts.items()):
        same = i > 0 and lay["scheme"] == next(iter(layouts.values()))["scheme"]
        out += ["", f"Our sort's layout at {n} pairs: "
                f"{tables.sort_layout_text(lay, scheme=not same)}."]
    return out


def skin_section(d: dict) -> list[str]:
    p = d["problem"]
    out = [f"`python bench/skin.py` ({p['points']} points x {p['k']} weights x batch "
           f"{p['batch']}, {p['joints']} joints):", ""] + tables.SKIN.markdown(d)
    out += ["", f"OpenCL / reference: {d['speedup_forward']:.1f}x forward, "
            f"{d['speedup_forward_backward']:.1f}x forward+backward."]
    return out


def ssim_section(d: dict) -> list[str]:
    fb = d["results"]["forward_backward"]
    return ([f"`{d['command']}` (the D-SSIM loss term, batch {d['batch']}, 3 x {d['size']} x "
             f"{d['size']}, median of {d['repeat']}, interleaved):", ""]
            + tables.SSIM.markdown(d)
            + ["", f"The fused kernel takes {1 / fb['torch_over_opencl']:.2f}x the torch SSIM's "
               "time for the loss and its gradient"
               + (" (it matches torch to 1e-5)." if d["matches_torch"] else
                  " -- but it did NOT match torch to 1e-5 in this run.")])


def peak_section(d: dict) -> list[str]:
    pk, kr = d["peak"], d["roofline"]
    f, b = pk["fma"], pk["bandwidth"]
    sz = kr["sizes"]
    out = [_made(d) + f": device peak {f['gflops']:.1f} GFLOP/s (float32 FMA, "
           f"best of vector widths and work-group sizes), {b['gbs']:.1f} GB/s (copy "
           f"{b['copy_gbs']:.1f}, read {b['read_gbs']:.1f}, {b['buffer_mb']:.0f} MB buffer); "
           f"ridge point {kr['ridge_flops_per_byte']:.1f} flop/byte. Avatar scene, "
           f"{kr['n']} Gaussians, {kr['size']}x{kr['size']} ({sz['M']} intersections, "
           f"{sz['Q']} pixel-splat pairs):", ""] + tables.PEAK.markdown(kr)
    out += ["", "Flops and bytes are estimates from the problem sizes (the formula of each is "
            "`model` in bench/results/peak.json); integer work counts as operations. "
            "% roofline: achieved GFLOP/s over min(peak, intensity x bandwidth). *: the "
            "kernel's bytes fit in the device's reported cache, so it can pass the DRAM "
            "bandwidth."]
    return out


def stress_section(d: dict) -> list[str]:
    out = [_made(d, f"; general scene, SH-3, median of {d['repeat']}") + ":", ""] \
        + tables.STRESS.markdown(d)
    out += [""] + [f"- {k['statement']}" for k in d["linearity"].values()]
    out.append(f"- Non-finite values in the images and every gradient: "
               f"{d['nonfinite_total']} ({'pass' if d['passed'] else 'FAIL'}).")
    return out


def avatar_animation_section(d: dict) -> list[str]:
    """fps.json's ``avatar_animation``: a trained avatar's end-to-end animation FPS."""
    a = d.get("avatar_animation")
    if not a:
        return []
    out = ["Avatar animation, " + _made(d, f"; {a['source']}, motion `{a['motion']}`") + ":",
           ""] + tables.FPS_AVATAR.markdown(a)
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
    out = [_made(d, f"; {d['setup']['source']}, {d['setup']['image_size']} px") + ":", ""] \
        + tables.TRAIN_TIME.markdown(d)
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
    pr, fr = d["protocol"], d["fronts"]
    out = [_made(d, f"; {d['data']['source']}; stage 1 only, {pr['iterations']} iterations "
                 "per configuration, motion refinement off") + ":", ""] \
        + tables.PARETO.markdown(d)
    out += ["", f"Pareto front, FPS against test PSNR (F): {', '.join(fr['fps_vs_test_psnr'])}; "
            f"training time against test PSNR (T): "
            f"{', '.join(fr['train_time_vs_test_psnr'])}. FPS: {pr['fps']}. PSNR: "
            f"{pr['psnr']}. A short budget: the PSNRs compare the configurations early in "
            f"training, not trained avatars. Plot: `bench/results/{Path(d['plot']).name}`."]
    return out


def pareto_hard_section(d: dict) -> list[str]:
    """pareto.py --time-budget: the budget-by-need plan against fixed configurations, each
    trained for the same wall time, scored at the subject's size."""
    tb, pr, fr = d["time_budget"], d["protocol"], d["fronts"]
    plan, mins = tb["plan"], tb["minutes"]
    load = d.get("load_average_start"), d.get("load_average_end")
    threads = " ".join(f"{k}={v}" for k, v in d.get("threads", {}).items())
    out = [_made(d, f"; {d['data']['path'].rsplit('/', 1)[-1]}; every row stage 1 for "
                 f"{mins:g} min of wall time") + ":", ""] + tables.PARETO_BUDGET.markdown(d)
    out += ["", f"The budget row is what `gavatar train --time-budget {mins:g}` plans for the "
            f"subject: {plan['image_size']} px, UV {plan['query_res']} ("
            + "; ".join(plan["reasons"]) + "). " + pr["training"][:1].upper() + pr["training"][1:]
            + ". PSNR: " + pr["psnr"]
            + f". Pareto front of FPS against box PSNR, test (t): "
            f"{', '.join(fr['fps_vs_test_psnr'])}; novel pose (n): "
            f"{', '.join(fr['fps_vs_novel_pose_psnr'])}. Plot: "
            f"`bench/results/{Path(d['plot']).name}`."]
    rows = d["results"]
    for key, what in (("test_box_psnr", "test"), ("novel_pose_box_psnr", "novel-pose")):
        best = max(rows, key=lambda r: r[key] if r[key] is not None else -1e9)
        b = next(r for r in rows if r["name"] == "budget")
        if best[key] is not None and b[key] is not None:
            out[-1] += (f" Best {what} box PSNR: {best['name']} {best[key]:.2f} dB"
                        + (", the budget row's choice." if best["config"] == b["config"] else
                           f"; the budget row {b[key]:.2f} dB ({b[key] - best[key]:+.2f})."))
    cut = [r["name"] for r in rows if r["iterations"] < r["total_iterations"]]
    if cut:
        out[-1] += (f" Cut by the {mins:g}-min cap before their schedule ended (their "
                    f"iterations ran slower than their probe's): {', '.join(cut)}.")
    if load[0] and load[1]:
        out[-1] += (f" Load average {load[0][0]:.2f} at the start, {load[1][0]:.2f} at the "
                    f"end (2 cores shared with other jobs)"
                    + (f"; run with {threads}" if threads else "") + ".")
    return out + [f"- {note}" for note in d.get("notes", [])]


def demo_section(d: dict) -> list[str]:
    """demo.json: the report.json of a ``gavatar demo`` run, copied into bench/results."""
    st, tt = d["steps_seconds"], d["training_seconds"]
    out = [f"`gavatar demo` ({d['date'][:10]}, {d['device'].split(' (')[0]}, backend "
           f"{d['backend']}; {d['gaussians']} Gaussians, "
           + ", ".join(f"{k} {v}" for k, v in d["schedule"].items()) + "):", ""] \
        + tables.DEMO.markdown(d)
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
    # a note added when the JSON was copied in (e.g. the machine's load during the run)
    return out + [f"- {note}" for note in d.get("notes", [])]


def ablation_section(d: dict) -> list[str]:
    """ablation.json: the paper's components on the hard subject, each row from scratch."""
    b = d["budget"]
    pr = d["protocol"]
    out = [_made(d, f"; subject `{Path(d['subject']['path']).name}` (poses "
                 f"{d['subject']['poses']}); {b['image_size']} px, UV {b['query_res']}, "
                 f"{b['epochs']} + {b['stage2_epochs']} epochs; load average "
                 f"{d['load_average_start'][0]:.1f} when this JSON's session started") + ":",
           ""] \
        + tables.ABLATION.markdown(d)
    out += ["", f"Test: {pr['test']}, {pr['refine_test_iters']} iterations per frame; "
            f"novel pose: {pr['novel_pose']}; box: {pr['box']}; without stage 2: "
            f"{pr['no_stage2']}; LPIPS {pr['lpips']}. Training time: the sum of the rows' "
            f"iteration times on a machine shared with other jobs. Plot: "
            f"`bench/results/{Path(d.get('plot') or 'ablation.png').name}`.", ""]
    for where, t in d.get("targets", {}).items():
        mr, s2 = t["motion_refinement_recovers_half"], t["stage2_gains_1db"]
        what = "subject's box" if where == "box" else "whole frame"
        if mr:
            frac = "-" if mr["fraction"] is None else f"{100 * mr['fraction']:.0f} %"
            out.append(f"- Target, motion refinement recovers at least half of the gap "
                       f"between estimated and true poses on novel-pose PSNR ({what}): "
                       f"without {mr['without_db']:.2f} dB, full {mr['full_db']:.2f} dB, "
                       f"true poses {mr['true_db']:.2f} dB: {frac} of the "
                       f"{mr['gap_db']:.2f} dB gap, "
                       f"{'met' if mr['met'] else 'not met'}.")
        if s2:
            out.append(f"- Target, stage 2 beats stage 1 on novel poses by at least 1 dB "
                       f"({what}): {s2['stage2_db']:.2f} against {s2['stage1_db']:.2f} dB, "
                       f"{s2['gain_db']:+.2f} dB, {'met' if s2['met'] else 'not met'}.")
    for note in d.get("notes", []):
        out.append(f"- {note}")
    return out


def train_ab_section(d: dict) -> list[str]:
    """train_ab_*.json: training iterations of checkouts side by side, interleaved."""
    names = ", ".join(f"{v['name']} = `{Path(v['checkout']).name}`"
                      + (f" ({', '.join(f'{k}={x}' for k, x in v['env'].items())})"
                         if v.get("env") else "") for v in d["variants"])
    loads = [r["loadavg"][0] for r in d.get("loadavg", [])]
    load = f"; load average {min(loads):.1f}-{max(loads):.1f}" if loads else ""
    return [_made(d, f"; {d['image_size']} px, {d['rounds']} rounds alternating the "
                     f"variants ({names}){load}") + ":", ""] + tables.TRAIN_AB.markdown(d)


def stage2_sweep_section(d: dict) -> list[str]:
    """stage2_sweep.json: stage-2 variants retrained from one stage 1, scored as ablation."""
    s1 = d["stage1"]["scores"]["novel_pose"]
    out = [_made(d) + ":", "", "| variant | overrides | stage-2 s | novel pose PSNR frame / "
           "box | gain over stage 1 |", "|---|---|---|---|---|"]
    for name, v in d["variants"].items():
        n = v["scores"]["novel_pose"]
        ov = ", ".join(f"{k}={x}" for k, x in v["overrides"].items()) or "(the demo's)"
        out.append(f"| {name} | {ov} | {v['stage2_seconds']:.0f} | {n['psnr']:.2f} / "
                   f"{n['box_psnr']:.2f} | {n['psnr'] - s1['psnr']:+.2f} |")
    out += ["", f"Stage 1 (the base): novel pose {s1['psnr']:.2f} / {s1['box_psnr']:.2f} dB. "
            + d["base_note"]]
    return out + [f"- {note}" for note in d.get("notes", [])]

def precision_section(d: dict) -> list[str]:
    """precision.json: the demo's schedule in each network precision at each seed."""
    out = [_made(d) + ":", "", "| precision (math) | seed | test PSNR stage 1 / 2 | novel pose "
           "1 / 2 | novel view 1 / 2 | iteration ms stage 1 / 2 |", "|---|---|---|---|---|---|"]
    for r in d["runs"]:
        cells = []
        for split in ("test", "novel_pose", "novel_view"):
            v = [r[f"stage{s}"]["splits"].get(split, {}).get("psnr") for s in (1, 2)]
            dv = [r["vs_first"][f"stage{s}"].get(split) for s in (1, 2)]
            cells.append(" / ".join("-" if x is None else f"{x:.2f}" + (
                f" ({e:+.2f})" if e else "") for x, e in zip(v, dv, strict=True)))
        out.append(f"| {r['precision']} ({r['math']}) | {r['seed']} | " + " | ".join(cells)
                   + f" | {r['stage1']['iteration_ms']:.1f} / "
                   f"{r['stage2']['iteration_ms']:.1f} |")
    return out + ["", f"In parentheses: the difference to {d['precisions'][0]} at the same "
                  "seed. Iterations are the training loop's own medians in each run (not "
                  "side by side: see the train_ab figures for speed)."]


#: (result file, its section) in the README's order; the first benchmarks' sections say
#: when their JSON is missing, the newer ones are left out until it exists
SECTIONS = [("demo", demo_section, False), ("fps", fps_section, True),
            ("sort", sort_section, True), ("skin", skin_section, True),
            ("ssim", ssim_section, False),
            ("train_ab_bf16", lambda d: ["Training iterations: the network in bfloat16 "
                                         "math (bf16, the default here) against float32 "
                                         "(f32) and the last stop's main (949d4cb):", ""]
             + train_ab_section(d), False),
            ("precision", precision_section, False),
            ("train_ab_malloc", lambda d: ["Training iterations: freed memory kept for the "
                                           "next iteration (after) against main before it "
                                           "(a514e2e):", ""]
             + train_ab_section(d), False),
            ("peak", peak_section, False), ("stress", stress_section, False),
            ("fps", avatar_animation_section, False), ("train_time", train_time_section, False),
            ("pareto", pareto_section, False), ("pareto_hard", pareto_hard_section, False),
            ("pareto_hard8", lambda d: ["The same with 8 minutes a row:", ""]
             + pareto_hard_section(d), False),
            ("ablation", ablation_section, False),
            ("ablation_refine", lambda d: ["Motion refinement with its controls (the prior, "
                                           "the delayed start, the depth held, zero-mean "
                                           "corrections):", ""] + ablation_section(d), False),
            ("ablation_stage2", lambda d: ["The hard subject training on exercises "
                                           "(`--train-motion exercise`), stage 2 against "
                                           "stage 1:", ""] + ablation_section(d), False),
            ("ablation_demo", lambda d: ["At the demo's budget (the exercise subject, "
                                         "refinement with its controls):", ""]
             + ablation_section(d), False),
            ("ablation_demo3", lambda d: ["At the demo's budget with refinement's refit "
                                          "(`--refit-epoch 12`, translations centred only):",
                                          ""] + ablation_section(d), False),
            ("ablation_demo2_refit40", lambda d: ["The same with 40 refit steps a frame:", ""]
             + ablation_section(d), False),
            ("stage2_sweep", lambda d: ["Stage 2's options at the demo's budget, each "
                                        "retrained from the true-pose row's stage 1 (where "
                                        "no pose error hides stage 2's gain):", ""]
             + stage2_sweep_section(d), False)]


def block() -> str:
    """The README's benchmark section (between the markers) from bench/results/*.json."""
    parts: list[str] = []
    for name, section, required in SECTIONS:
        d = _load(name)
        lines = section(d) if d else [f"(no bench/results/{name}.json yet)"] if required else []
        if lines:
            parts += lines + [""]
    return "\n".join(parts).rstrip()


def readme_parts(text: str) -> tuple[str, str, str] | None:
    """(before the block, the block, after it) of the README's text; None without markers."""
    if BEGIN not in text or END not in text:
        return None
    head, rest = text.split(BEGIN, 1)
    inner, tail = rest.split(END, 1)
    return head, inner.strip("\n"), tail


def main() -> int:
    readme = ROOT / "README.md"
    parts = readme_parts(readme.read_text())
    if parts is None:
        print(f"README.md lacks the markers {BEGIN} ... {END}", file=sys.stderr)
        return 1
    head, _, tail = parts
    readme.write_text(head + BEGIN + "\n" + block() + "\n" + END + tail)
    print("updated README.md")
    return 0


if __name__ == "__main__":
    sys.exit(main())

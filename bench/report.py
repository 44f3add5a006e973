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


def main() -> int:
    parts = []
    for name, fn in (("fps", fps_section), ("sort", sort_section), ("skin", skin_section)):
        d = _load(name)
        parts += (fn(d) if d else [f"(no bench/results/{name}.json yet)"]) + [""]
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

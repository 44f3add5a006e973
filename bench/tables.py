"""The benchmarks' tables, each specified once: the script prints it as text, and
bench/report.py writes the same table as Markdown into the README.

A ``Table`` reads one JSON document (a result file, or a part of one) and holds its
columns: a header, where the value is in a row (a dotted key path or a function of the
row) and how it is formatted. A column may carry a shorter header for the terminal, or
belong to one rendering only (a diagnostic the README leaves out). Only the standard
library: report.py runs without torch.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

Getter = str | Callable[[dict], Any]


@dataclass(frozen=True)
class Col:
    header: str               #: the Markdown header (and the terminal's, unless ``short``)
    value: Getter             #: "a.b.c" (missing: "-") or a function of the row
    fmt: str = "{}"           #: a str.format template for the value; None shows "-"
    short: str | None = None  #: the terminal's header
    left: bool = False        #: left-aligned in the terminal (labels)
    only: str | None = None   #: "text" or "markdown": shown in that rendering only

    def cell(self, row: dict) -> str:
        if callable(self.value):
            v = self.value(row)
        else:
            v = row
            for k in self.value.split("."):
                v = v.get(k) if isinstance(v, dict) else None
        return "-" if v is None else self.fmt.format(v)


@dataclass(frozen=True)
class Raw:
    """A row given as ready cells (e.g. a skipped measurement's reason), the rest empty."""

    cells: list[str]


@dataclass(frozen=True)
class Table:
    columns: list[Col] | Callable[[dict], list[Col]]
    rows: Callable[[dict], list[dict | Raw]]
    #: a line printed under the terminal table (the README has its own prose)
    note: str | Callable[[dict], str] = ""

    def _cols(self, doc: dict, rendering: str) -> list[Col]:
        cols = self.columns(doc) if callable(self.columns) else self.columns
        return [c for c in cols if c.only in (None, rendering)]

    def _cells(self, doc: dict, rendering: str) -> tuple[list[Col], list[list[str] | Raw]]:
        cols = self._cols(doc, rendering)
        return cols, [r if isinstance(r, Raw) else [c.cell(r) for c in cols]
                      for r in self.rows(doc)]

    def markdown(self, doc: dict) -> list[str]:
        """The table as Markdown lines: header, separator, a line per row."""
        cols, rows = self._cells(doc, "markdown")

        def line(cells):
            return "|" + "|".join(f" {c} " if c else " " for c in cells) + "|"

        out = [line(c.header for c in cols), "|---" * len(cols) + "|"]
        for r in rows:
            out.append(line(r.cells + [""] * (len(cols) - len(r.cells))
                            if isinstance(r, Raw) else r))
        return out

    def text(self, doc: dict) -> str:
        """The table for the terminal: columns padded to their widest cell (a Raw row's
        cells run past them), the note below."""
        cols, rows = self._cells(doc, "text")
        heads = [c.short or c.header for c in cols]
        widths = [max([len(h)] + [len(r[i]) for r in rows if not isinstance(r, Raw)])
                  for i, h in enumerate(heads)]

        def line(cells):
            return " ".join(c.ljust(w) if col.left else c.rjust(w)
                            for c, w, col in zip(cells, widths, cols, strict=False)).rstrip()

        out = [line(heads)] + [line(r.cells if isinstance(r, Raw) else r) for r in rows]
        note = self.note(doc) if callable(self.note) else self.note
        return "\n".join(out + ([note] if note else []))


def _items(d: dict, key: str = "name") -> list[dict]:
    """A {name: record} mapping as rows carrying their name."""
    return [{key: k, **v} for k, v in d.items()]


# --- bench/fps.py -----------------------------------------------------------------------

FPS = Table(
    [Col("scene", "scene", left=True), Col("backend", "backend", left=True),
     Col("forward FPS", "forward.fps", "{:.2f}", "fwd FPS"),
     Col("fwd+bwd FPS", "forward_backward.fps", "{:.2f}", "f+b FPS"),
     Col("project ms", "forward.ms.project", "{:.1f}", "project"),
     Col("bin+sort ms", "forward.ms.bin+sort", "{:.1f}", "bin+sort"),
     Col("(of which sort)", "forward.kernel_ms.sort", "{:.1f}", "(sort)"),
     Col("blend ms", "forward.ms.blend", "{:.1f}", "blend"),
     Col("backward ms", "forward_backward.ms.backward", "{:.1f}", "backward"),
     Col("peak RSS MB", "peak_rss_mb", "{:.0f}", "peak MB"),
     Col("PSNR vs float64", "error_vs_float64_reference.psnr_db", "{:.1f} dB", "PSNR"),
     Col("max abs", "error_vs_float64_reference.max_abs", "{:.1e}")],
    rows=lambda d: d["results"],
    note="(ms, wall time per stage; (sort): the sort kernels' share of bin+sort, from "
         "OpenCL profiling events; PSNR and max abs against the float64 reference)")


def _avatar_columns(a: dict) -> list[Col]:
    return ([Col("stage", "stage"), Col("backend", "backend", left=True), Col("size", "size"),
             Col("FPS", "fps", "{:.2f}"), Col("ms/frame", "ms_per_frame", "{:.1f}", "ms")]
            + [Col(f"{k} ms", f"breakdown_ms.{k}", "{:.1f}", k) for k in a["breakdown_keys"]]
            + [Col("frames", "frames"),
               Col("vs paper", lambda r: r["fps"] / a["paper_fps"], "{:.2f}x")])


#: fps.json's ``avatar_animation``: a trained avatar's animation, per stage and backend
FPS_AVATAR = Table(
    _avatar_columns, rows=lambda a: a["results"],
    note=lambda a: f"(ms per frame, wall time per stage, medians; paper: {a['paper_fps']:.0f} "
    "FPS on an RTX 3090. Stage 1 decodes once and reuses it, so its network is ~0; stage 2 "
    "runs the pose encoder and decoder every frame. sort: the sort kernels' share of "
    "bin+sort (OpenCL profiling events); the torch reference's sort is inside bin.)")


# --- bench/sort.py, bench/skin.py -------------------------------------------------------

def sort_layout_text(lay: dict, scheme: bool = True) -> str:
    """ops.sort.layout's description of the sort that ran, in one line (``scheme``: with
    the scheme's description ahead of the plan)."""
    if "buckets" in lay:
        plan = (f"1 pass of {lay['radix_bits']} bits into {lay['buckets']} buckets "
                f"({lay['blocks']} blocks of {lay['block_size']}), then "
                f"{lay['bucket_passes']} in-cache passes of {lay['bucket_radix_bits']} bits "
                "in each bucket")
    else:
        plan = (f"{lay['passes']} passes of {lay['radix_bits']} bits, {lay['blocks']} blocks "
                f"of {lay['block_size']}, scan {lay['scan']}")
    launches = f"; {lay['launches']} launches" if "launches" in lay else ""
    head = f"{lay['scheme']}; " if scheme else ""
    return f"{head}{lay['device_kind']} plan: {plan}{launches}"


SORT = Table(
    [Col("sort", "name", left=True), Col("pairs", "n"), Col("Mkeys/s", "mkeys_per_s", "{:.1f}"),
     Col("best Mkeys/s", "best_mkeys_per_s", "{:.1f}", "best", only="text"),
     Col("ms", lambda r: 1e3 * r["median_s"], "{:.1f}"),
     Col("vs torch.sort", "ratio_vs_torch", "{:.2f}x"), Col("vs", "vs", only="text"),
     Col("check", lambda r: "ok" if r["correct"] else "WRONG", only="text")],
    rows=lambda d: [Raw([n, f"skipped: {r['skipped']}"]) if "skipped" in r else {"name": n, **r}
                    for n, r in d["results"].items()],
    note="(median; best: the fastest run; vs torch.sort: against the torch row with the "
    "same kind of outputs, fresh or reused (out=); check: equal to torch's stable sort)")

SSIM = Table(
    [Col("pass", "mode", left=True),
     Col("OpenCL ms", "opencl.ms", "{:.2f}"), Col("torch ms", "torch.ms", "{:.2f}"),
     Col("torch / OpenCL", "torch_over_opencl", "{:.2f}x", "ratio"),
     Col("loss diff", "max_abs_diff_loss", "{:.1e}", only="text")],
    rows=lambda d: [{"mode": m, **r} for m, r in d["results"].items()],
    note="(D-SSIM loss of one batch; photometric: training's L1 + D-SSIM loss and PSNR; "
    "medians, interleaved; loss diff: |OpenCL - torch|)")

SKIN = Table(
    [Col("backend", "backend", left=True),
     Col("forward ms", lambda r: 1e3 * r["forward_s"], "{:.1f}", "fwd ms"),
     Col("forward points/s", "forward_points_per_s", "{:.2e}", "fwd pts/s", only="text"),
     Col("fwd+bwd ms", lambda r: 1e3 * r["forward_backward_s"], "{:.1f}"),
     Col("fwd+bwd points/s", "forward_backward_points_per_s", "{:.2e}", "fwd+bwd pts/s"),
     Col("max err fwd", "error.forward", "{:.2e}", only="text"),
     Col("max err grad", "error.backward", "{:.2e}", only="text")],
    rows=lambda d: [{"backend": be, **d["results"][be],
                     "error": d.get("max_error_vs_float64", {}).get(be, {})}
                    for be in ("opencl", "torch")],
    note=lambda d: f"(errors vs a float64 reference; output magnitude "
    f"{d['magnitude']['forward']:.3g}, gradient magnitude {d['magnitude']['backward']:.3g})")


# --- bench/peak.py, bench/stress.py -----------------------------------------------------

#: peak.json's ``roofline``: each rasterizer kernel against the device's peak
PEAK = Table(
    [Col("kernel", "name", left=True), Col("ms", "ms", "{:.2f}"),
     Col("GFLOP/s", "gflops", "{:.2f}"), Col("GB/s", "gbs", "{:.2f}"),
     Col("flop/byte", "arithmetic_intensity", "{:.2f}", "flop/B"), Col("bound", "bound"),
     Col("% peak FLOP/s", lambda r: 100 * r["fraction_of_peak_flops"], "{:.1f}%", "%peakF"),
     Col("% peak GB/s", lambda r: 100 * r["fraction_of_peak_bw"], "{:.1f}%", "%peakBW"),
     Col("% roofline", lambda r: f"{100 * r['fraction_of_roofline']:.1f}%"
         + (" *" if r.get("fits_in_cache") else ""), short="%roof")],
    rows=lambda kr: _items(kr["kernels"]),
    note="(flops and bytes are estimates from the problem sizes: see 'model' in the JSON; "
         "%roof: achieved GFLOP/s / min(peak, intensity x bandwidth); *: the bytes fit in "
         "the device's cache, so more than the DRAM bandwidth is possible)")

STRESS = Table(
    [Col("Gaussians", "n", short="N"), Col("size", "size"),
     Col("forward ms", "forward_ms", "{:.1f}", "fwd ms"),
     Col("fwd+bwd ms", "forward_backward_ms", "{:.1f}", "f+b ms"),
     Col("intersections", "num_intersections", short="isects"),
     Col("peak RSS MB", "peak_rss_mb", "{:.0f}", "peak MB"),
     Col("fwd+bwd ns/Gaussian", lambda r: 1e6 * r["forward_backward_ms"] / r["n"], "{:.1f}",
         "ns/G f+b"),
     Col("fwd+bwd ns/pixel", lambda r: 1e6 * r["forward_backward_ms"] / r["pixels"], "{:.1f}",
         "ns/px f+b"),
     Col("non-finite", "nonfinite_total", short="nonfinite")],
    rows=lambda d: d["results"] + [Raw([str(s["n"]), str(s["size"]), f"skipped: {s['reason']}"])
                                   for s in d.get("skipped", [])])


# --- bench/train_time.py, bench/pareto.py -----------------------------------------------

TRAIN_TIME = Table(
    lambda d: [Col("stage", "stage"), Col("backend", "backend", left=True)]
    + [Col(f"{k} ms", lambda r, k=k: 1e3 * r["phases_s"][k], "{:.1f}", k)
       for k in d["phase_keys"]],
    rows=lambda d: d["phases"],
    note="(ms per iteration, batch 1; medians after warm-up; total = data + the loop's timed "
         "step; other: the loop's bookkeeping, not in total)")


# --- bench/train_ab.py --------------------------------------------------------------------
TRAIN_AB_PHASES = ("network", "skinning", "rasterize", "loss", "backward", "optimizer", "total")


def _train_ab_rows(d: dict) -> list[dict]:
    return [{"stage": st, "name": v["name"], **v[f"stage{st}_ms"],
             "ratio": v.get(f"stage{st}_ratio"), "min": v.get(f"stage{st}_min_total_ms")}
            for st in (1, 2) for v in d["variants"]]


TRAIN_AB = Table(
    [Col("stage", "stage"), Col("variant", "name", left=True)]
    + [Col(f"{k} ms", k, "{:.1f}", k) for k in TRAIN_AB_PHASES]
    + [Col("ratio", "ratio", "{:.2f}x"), Col("fastest ms", "min", "{:.1f}", "min")],
    rows=_train_ab_rows,
    note="(ms per training iteration, medians over the rounds; ratio: total / the first "
         "variant's)")

def _front(d: dict) -> Callable[[dict], str]:
    fr = d["fronts"]
    return lambda r: (("F" if r["name"] in fr["fps_vs_test_psnr"] else "")
                      + ("T" if r["name"] in fr["train_time_vs_test_psnr"] else "")) or "-"


PARETO = Table(
    lambda d: [
        Col("config", "name", left=True), Col("axis", "axis", left=True),
        Col("UV", "config.query_res"), Col("image", "config.image_size", short="img"),
        Col("MLP", lambda r: f"{r['config']['mlp_depth']}x{r['config']['mlp_width']}"),
        Col("channels", "config.feat_channels", short="ch"),
        Col("kernel", "variant", left=True), Col("Gaussians", "num_gaussians", short="Gauss"),
        Col("s/iter", "s_per_iter", "{:.3f}"),
        Col("min", "s_per_iter_min", "{:.3f}", only="text"),
        Col("budget s", "budget_s", "{:.1f}"), Col("FPS", "fps", "{:.2f}"),
        Col("test PSNR", "test_psnr", "{:.2f}", "test dB"),
        Col("novel-pose PSNR", "novel_pose_psnr", "{:.2f}", "novel dB"),
        Col("front", _front(d), left=True)],
    rows=lambda d: d["results"],
    note="(front: F on the FPS-vs-test-PSNR front, T on the training-time-vs-test-PSNR "
         "front; s/iter: median, min: fastest iteration; budget s = median s/iter x "
         "iterations; FPS: stage-1 animation at the render size, decode cached, median)")


def _fb(frame: str, box: str) -> Callable[[dict], str | None]:
    return lambda r: None if r.get(frame) is None else f"{r[frame]:.2f} / {r[box]:.2f}"


def _budget_front(d: dict) -> Callable[[dict], str]:
    fr = d["fronts"]
    return lambda r: (("t" if r["name"] in fr["fps_vs_test_psnr"] else "")
                      + ("n" if r["name"] in fr["fps_vs_novel_pose_psnr"] else "")) or "-"


#: bench/pareto.py --time-budget: every row trained for the same wall time.
PARETO_BUDGET = Table(
    lambda d: [
        Col("config", lambda r: r["name"] + (f" (= {r['same_as']})" if r.get("same_as")
                                             else ""), left=True),
        Col("UV", "config.query_res"), Col("image", "config.image_size", short="img"),
        Col("Gaussians", "num_gaussians", short="Gauss"),
        Col("epochs", "epochs", short="ep"),
        Col("iterations (of the schedule)",
            lambda r: f"{r['iterations']} / {r['total_iterations']}", short="iters"),
        Col("s/iter", "s_per_iter", "{:.3f}"), Col("train s", "wall_s", "{:.0f}"),
        Col("FPS", "fps", "{:.1f}"),
        Col("test PSNR (frame / box)", _fb("test_psnr", "test_box_psnr"), short="test dB"),
        Col("novel-pose PSNR (frame / box)", _fb("novel_pose_psnr", "novel_pose_box_psnr"),
            short="novel dB"),
        Col("front", _budget_front(d), left=True)],
    rows=lambda d: d["results"],
    note="(every row trained for the same wall time; PSNR at the subject's size, renders "
         "enlarged; front: on the FPS-against-box-PSNR front of test (t) or novel pose (n))")


# --- the demo's report.json (README only) -----------------------------------------------

_SPLITS = ("test", "novel_pose", "novel_view")  # the report's keys are sorted: this order

DEMO = Table(
    [Col("split", lambda r: f"{r['split']} ({r['1']['frames']} frames)", left=True),
     Col("stage 1 PSNR", "1.psnr", "{:.2f} dB"), Col("stage 1 SSIM", "1.ssim", "{:.4f}"),
     Col("stage 2 PSNR", "2.psnr", "{:.2f} dB"), Col("stage 2 SSIM", "2.ssim", "{:.4f}")],
    rows=lambda d: [{"split": s, "1": d["metrics"]["1"][s], "2": d["metrics"]["2"][s]}
                    for s in sorted(d["metrics"]["1"], key=lambda k: _SPLITS.index(k)
                                    if k in _SPLITS else len(_SPLITS))])


# --- bench/ablation.py ------------------------------------------------------------------

_ABLATION_LABELS = {"full": "full method", "no_stage2": "without stage 2",
                    "no_motion_refinement": "without motion refinement",
                    "no_regularisers": "without the regularisers",
                    "true_poses": "with true poses (ceiling)"}


def _pair(split: str, metric: str, fmt: str) -> Callable[[dict], str | None]:
    """'frame / box' of a row's ``metric`` on ``split``."""
    def get(r: dict) -> str | None:
        s = r.get("scores", {}).get(split)
        if s is None or metric not in s:
            return None
        return f"{fmt.format(s[metric])} / {fmt.format(s['box'][metric])}"
    return get


def _ablation_columns(d: dict) -> list[Col]:
    lp = any("lpips" in (r.get("scores", {}).get("test") or {}) for r in d["rows"].values())
    cols = [Col("row", lambda r: _ABLATION_LABELS.get(r["name"], r["name"]), left=True),
            Col("paper's claim", lambda r: d["claims"].get(r["name"]), only="markdown"),
            Col("train min", lambda r: r["train_seconds"] / 60, "{:.1f}", "min"),
            Col("test PSNR (frame / box)", _pair("test", "psnr", "{:.2f}"), short="test dB"),
            Col("test SSIM (frame / box)", _pair("test", "ssim", "{:.4f}"), short="test SSIM"),
            Col("test box PSNR, poses unrefined", "scores.test_unrefined.box.psnr", "{:.2f}",
                short="unref dB"),
            Col("novel-pose PSNR (frame / box)", _pair("novel_pose", "psnr", "{:.2f}"),
                short="novel dB"),
            Col("novel-pose SSIM (frame / box)", _pair("novel_pose", "ssim", "{:.4f}"),
                short="novel SSIM")]
    if lp:
        cols += [Col("test LPIPS (frame / box)", _pair("test", "lpips", "{:.4f}"),
                     short="test LPIPS"),
                 Col("novel-pose LPIPS (frame / box)", _pair("novel_pose", "lpips", "{:.4f}"),
                     short="novel LPIPS")]
    cols.append(Col("train pose error deg (stored -> after stage 1)",
                    lambda r: None if not r.get("pose_error") else
                    f"{r['pose_error']['stored_deg']:.2f} -> {r['pose_error']['refined_deg']:.2f}",
                    short="pose err deg"))
    cols.append(Col("train surface error cm (stored -> after stage 1)",
                    lambda r: None if (r.get("pose_error") or {}).get("refined_vertex_cm")
                    is None else f"{r['pose_error']['stored_vertex_cm']:.2f} -> "
                         f"{r['pose_error']['refined_vertex_cm']:.2f}",
                    short="surf err cm"))
    return cols


ABLATION = Table(
    _ablation_columns,
    rows=lambda d: _items(d["rows"]),
    note="(frame / box: over the whole frame / over the subject's bounding box; test: "
         "estimated test poses refined with the avatar frozen; novel pose: the true poses; "
         "unrefined: the test poses as estimated; pose error: the training poses' mean "
         "rotation error against the truth over the joints the estimate got wrong; surface "
         "error: the posed body's mean vertex distance from the truth's, translation "
         "included)")

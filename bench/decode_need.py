"""How much of the avatar decoder's work goes to Gaussians no pixel of a frame sees (issue 13,
item 5), and how much of it could be skipped without changing the loss's gradients.

    python bench/decode_need.py                 # a fresh DEMO model on the generated subject
    python bench/decode_need.py --run RUN       # a trained run's stage-1 model and its data
    python bench/decode_need.py --quick         # the toy model (run by the tests)

Per training frame, the avatar is rendered as training renders it and an image loss with a
random weight per pixel is differentiated: a Gaussian that no pixel sees gets an exactly
zero colour gradient. It is counted as culled (radius 0: behind the camera, outside the
image) or on screen but unseen (occluded: every pixel it covers stopped blending before
it). The decoder's multiply-adds are then split into what every Gaussian needs whatever
the frame (the convolutions feed every texel; the MLP trunk and the offset and scale heads
feed the offset and scale regularisers, which see every Gaussian) and what only a seen
Gaussian needs (the colour head): the share that decoding only what a frame needs could
skip exactly. Also the feature-map pixels that no texel samples (the last convolution's
outputs there are used by nothing, in any frame).
"""

from __future__ import annotations

import sys

import numpy as np
import torch
from avatars import small_subject
from common import BenchParser, command, environment, print_environment, write_json

from gavatar_cl.app.demo import DEMO, MODEL_KEYS, QUICK
from gavatar_cl.avatar.model import AvatarConfig
from gavatar_cl.camera import settings_from_K
from gavatar_cl.data import load_subject
from gavatar_cl.rendering import rasterize_gaussians
from gavatar_cl.runs import build_model, load_run, split_tensors


def decoder_macs(model) -> dict:
    """Forward multiply-adds of one decode, by part (backward: about twice each)."""
    c, r = model.config.feat_channels, model.config.feat_res
    m = model.num_gaussians
    convs = sum(conv.in_channels * conv.out_channels * conv.kernel_size[0]
                * conv.kernel_size[1] * r * r for conv in model.convs
                if isinstance(conv, torch.nn.Conv2d))
    trunk = m * sum(layer.in_features * layer.out_features for layer in model.mlp.layers)
    width = model.mlp.head.in_features
    heads = {k: m * width * n for k, n in model.heads.items()}
    return {"convolutions": convs, "mlp_trunk": trunk, **{f"head_{k}": v
                                                          for k, v in heads.items()},
            "sampling": m * c * model.tap_index.shape[1]}


def frame_visibility(model, images, K, ext, size: int, bg, frames, backend: str) -> list[dict]:
    with torch.no_grad():
        dec = model.decode()
    out = []
    for i in frames:
        with torch.no_grad():
            pose, trans = model.frame_pose([i])
            p = model.posed(pose, trans, backend=backend, decoded=dec)
        means = p.means[0].detach().contiguous()
        colors = dec.colors[0].detach().clone().requires_grad_(True)
        e = ext if ext.ndim == 2 else ext[i]
        st = settings_from_K(e, K, size, size, bg=bg, fixed_opacity=1.0)
        img, radii, _ = rasterize_gaussians(means, None, None, None, colors,
                                            dec.scales[0].detach(), None, None, st,
                                            backend=backend)
        g = torch.Generator().manual_seed(i)
        w = torch.rand(img.shape, generator=g) + 0.5  # every pixel's loss weight nonzero
        (img * w).sum().backward()
        seen = colors.grad.abs().sum(1) > 0
        culled = radii.reshape(-1) == 0
        n = len(seen)
        out.append({"frame": int(i), "gaussians": n, "seen": int(seen.sum()),
                    "culled": int(culled.sum()), "on_screen_unseen": int((~seen & ~culled).sum()),
                    "unseen_share": float((~seen).sum()) / n})
    return out


def main(argv=None) -> int:
    p = BenchParser(__doc__, "decode_need", "the toy model, 2 frames")
    p.add_argument("--run", default=None, help="a trained run (its stage-1 model)")
    p.add_argument("--frames", type=int, default=10, help="training frames measured")
    p.add_argument("--backend", default="opencl", choices=("opencl", "torch"))
    args = p.parse_args(argv)
    env = environment()
    print_environment(env)
    if args.run:
        model, cfg, subject = load_run(args.run, stage=1)
        size = int(cfg["image_size"])
        tr = subject["train"]
        source = f"run {args.run} (stage 1)"
    else:
        sched = QUICK if args.quick else DEMO
        size, n_train = (64, 4) if args.quick else (256, 20)
        subject = load_subject(small_subject(size, n_train, 2), splits=["train"])
        torch.manual_seed(0)
        model = build_model(subject, AvatarConfig(**{k: sched[k] for k in MODEL_KEYS}))
        tr = subject["train"]
        source = "a fresh DEMO model" if not args.quick else "a fresh QUICK model"
    images, K, ext, _, _ = split_tensors(tr, size, model.body.num_joints)
    frames = range(min(args.frames if not args.quick else 2, len(tr)))
    vis = frame_visibility(model, images, K, ext, size, (1.0, 1.0, 1.0), frames,
                           args.backend)
    macs = decoder_macs(model)
    total = sum(macs.values())
    share = float(np.mean([v["unseen_share"] for v in vis]))
    skippable = share * macs.get("head_color", 0)
    r = model.config.feat_res
    sampled = int(torch.unique(model.tap_index[model.tap_weight > 0]).numel())
    unused_px = 1 - sampled / (r * r)
    last = model.convs[-1]
    last_macs = last.in_channels * last.out_channels * 25 * r * r
    print(f"{source}: {model.num_gaussians} Gaussians, {size}x{size}, {len(vis)} frames")
    culled = float(np.mean([v["culled"] / v["gaussians"] for v in vis]))
    hidden = float(np.mean([v["on_screen_unseen"] / v["gaussians"] for v in vis]))
    print(f"  unseen per frame: {100 * share:.1f} % (culled {100 * culled:.1f} %, on screen "
          f"but occluded {100 * hidden:.1f} %)")
    print("  decoder multiply-adds per forward: " + ", ".join(
        f"{k} {v / 1e6:.0f} M ({100 * v / total:.1f} %)" for k, v in macs.items()))
    print(f"  exactly skippable for the unseen (their colour head): {skippable / 1e6:.1f} M, "
          f"{100 * skippable / total:.2f} % of the decoder; everything else feeds the "
          f"regularisers (offset, scale), which see every Gaussian")
    print(f"  feature-map pixels no texel samples: {100 * unused_px:.1f} % (the last "
          f"convolution's {unused_px * last_macs / 1e6:.0f} M multiply-adds there, "
          f"{100 * unused_px * last_macs / total:.1f} % of the decoder, in every frame)")
    out = write_json(args.json, {
        "benchmark": "decode_need", "command": command("decode_need.py", argv),
        "environment": env, "source": source, "image_size": size,
        "num_gaussians": model.num_gaussians, "frames": vis, "unseen_share": share,
        "culled_share": culled, "occluded_share": hidden,
        "decoder_macs": macs, "skippable_macs": skippable,
        "skippable_share": skippable / total, "unsampled_feature_pixels": unused_px,
        "last_conv_unsampled_macs": unused_px * last_macs})
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""The hard synthetic subject (``gavatar synth --preset hard``): estimated poses beside the
truth, loose clothing that moves on its own, a segmenter's masks, a backdrop, fine texture.

A small subject (64x64, a few frames per split) is generated once per module.
"""

from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest
import torch

from gavatar_cl.app.cli import main
from gavatar_cl.body import load_anny
from gavatar_cl.data import (
    TRUE_MASK_DIR,
    TRUE_POSE_FILE,
    DatasetError,
    load_subject,
    load_true_masks,
    load_true_poses,
    motions,
    synth,
)
from gavatar_cl.data.garments import SKIRT_COLUMNS, SKIRT_RINGS, Dresser
from gavatar_cl.data.pose_errors import (
    ESTIMATOR_JOINTS,
    log_rotation,
    rodrigues,
    rotation_error_deg,
)
from gavatar_cl.data.raycast import vertex_normals
from gavatar_cl.data.texture import SHIRT, TROUSERS, classify, paint_texture
from tests.test_data_synth import _files, _silhouette

MASK_PX = 2.0
HARD = synth.SynthConfig.preset("hard", size=64, n_train=8, n_test=4, n_novel_pose=4,
                                n_novel_view=2, supersample=2, texture_size=256, seed=3,
                                mask_error=MASK_PX)


@pytest.fixture(scope="module")
def body():
    return load_anny(shape_space=False)


@pytest.fixture(scope="module")
def subject(tmp_path_factory, body):
    return synth.generate(tmp_path_factory.mktemp("hard") / "s", HARD, progress=False,
                          body=body)


def test_preset_and_metadata(subject):
    assert (HARD.pose_error, HARD.garment, HARD.backdrop, HARD.fine_texture) == \
        (4.0, "skirt", "procedural", True)
    assert synth.SynthConfig.preset("hard", size=256).mask_error == pytest.approx(1.5)
    meta = json.loads((subject / "metadata.json").read_text())
    opts = meta["generator"]["options"]
    assert opts["pose_error"] == 4.0 and opts["garment"] == "skirt" and opts["mask_error"] == 2
    assert meta["poses"] == "estimated" and meta["true_pose_file"] == TRUE_POSE_FILE
    assert meta["true_mask_dir"] == TRUE_MASK_DIR
    assert meta["body_model"]["phenotype"] != meta["true_phenotype"]  # a wrong shape
    sub = load_subject(subject)
    assert not sub.poses_exact  # motion refinement on by default
    assert not sub.masks_soft  # the segmenter's masks are binarised
    assert isinstance(meta["background"], str) and sub.background_rgb == (255, 255, 255)
    for name in ("backdrop.png", "skirt_texture.png", "hair_texture.png"):
        assert (subject / name).is_file()


def test_stored_poses_carry_the_configured_error(subject):
    sub = load_subject(subject)
    names = list(sub.metadata["body_model"]["joint_names"])
    est_j = [names.index(j) for j in ESTIMATOR_JOINTS]
    other = [j for j in range(len(names)) if j not in est_j]
    errs, steps = [], []
    for split in ("train", "test"):
        true = load_true_poses(subject, split)
        est = sub[split]
        a = rotation_error_deg(est.body_pose[:, est_j], true["body_pose"][:, est_j])
        errs.append(a)
        assert np.array_equal(est.body_pose[:, other], true["body_pose"][:, other])
        w = log_rotation(rodrigues(est.body_pose[:, est_j].astype(np.float64))
                         @ np.swapaxes(rodrigues(true["body_pose"][:, est_j]
                                                 .astype(np.float64)), -1, -2))
        steps.append(((w[1:] - w[:-1]) ** 2).sum(-1).mean() / (w ** 2).sum(-1).mean())
        dt = est.trans - true["trans"]
        depth = np.sqrt((dt[:, 1] ** 2).mean())
        assert 0.25 * 0.025 < depth < 3 * 0.025, depth
    rms = np.sqrt(np.mean(np.concatenate(errs) ** 2))
    assert 0.7 * HARD.pose_error < rms < 1.3 * HARD.pose_error, rms
    # Smooth over time: frame-to-frame changes are smaller than the error (white noise: 2x).
    assert max(steps) < 1.0, steps
    for split in ("novel_pose", "novel_view"):  # evaluated with the truth
        true = load_true_poses(subject, split)
        assert np.array_equal(sub[split].body_pose, true["body_pose"])
        assert np.array_equal(sub[split].trans, true["trans"])


def _parts_silhouette(parts, K, E, size):
    return np.maximum.reduce([_silhouette(p.vertices, p.faces, K, E, size) for p in parts])


def test_truth_reproduces_the_rendered_meshes(subject, body):
    sub = load_subject(subject)
    tb = sub.true_body_model(shape_space=False)
    assert tb.extras["phenotype"] == sub.metadata["true_phenotype"]
    est_body = sub.body_model(shape_space=False)
    dresser = Dresser(tb)
    textures = {"body": None, "skirt": None, "hair": None}
    worse = []
    for split in ("train", "novel_pose"):
        s = sub[split]
        true = load_true_poses(subject, split)
        masks = load_true_masks(subject, split)
        for i in (0, len(s) - 1):
            fits = []
            for bm, pose, trans in ((tb, true["body_pose"], true["trans"]),
                                    (est_body, s.body_pose, s.trans)):
                out = bm.pose(torch.as_tensor(pose[i:i + 1]),
                              translation=torch.as_tensor(trans[i:i + 1]), backend="torch")
                T = bm.pose(torch.as_tensor(pose[i:i + 1]), backend="torch").transforms
                parts = synth.subject_parts(dresser, bm, pose[i].astype(np.float64),
                                            out.vertices[0].double().numpy(),
                                            T[0].double().numpy(),
                                            trans[i].astype(np.float64), textures)
                ref = _parts_silhouette(parts, s.intrinsic, s.extrinsics[i], 64)
                m = masks[i] / 255.0
                inter = ((m > 0.5) & (ref > 0.5)).sum()
                union = ((m > 0.5) | (ref > 0.5)).sum()
                fits.append((inter / union, np.abs(m - ref).mean()))
            (iou, err), (_, err_est) = fits
            assert iou > 0.93 and err < 0.02, (split, i, iou, err)
            if split == "train":
                worse.append(err_est > err)
    assert all(worse)  # the estimated poses do not reproduce the frames


def _nearest(a, b):
    d = np.linalg.norm(a[:, None] - b[None], axis=-1)
    return d.argmin(1), d.min(1)


def test_garment_moves_differently_from_the_body(body):
    dresser = Dresser(body)
    names = list(body.joint_names)
    rest = torch.zeros(1, body.num_joints, 3)
    kick = rest.clone()
    kick[0, names.index("upperleg01.L")] = torch.tensor([-1.0, 0.0, 0.0])  # thigh forward
    kick[0, names.index("lowerleg01.L")] = torch.tensor([0.9, 0.0, 0.0])  # knee bent
    zero = np.zeros(3)
    posed = {}
    for name, pose in (("rest", rest), ("kick", kick)):
        out = body.pose(pose, backend="torch")
        T = out.transforms[0].double().numpy()
        posed[name] = (out.vertices[0].double().numpy(),
                       dresser.pose_skirt(T, out.joints[0].double().numpy(), zero),
                       dresser.pose_hair(T, zero))
    bv0, sk0, _ = posed["rest"]
    bv1, sk1, _ = posed["kick"]
    # Its own mesh: the hem hangs clear of the body at rest.
    hem = slice((SKIRT_RINGS - 1) * SKIRT_COLUMNS, None)
    idx, dist = _nearest(sk0, bv0)
    assert dist[hem].min() > 0.01
    # Under the same pose change, a skirt vertex does not move with its nearest body vertex.
    gap = np.linalg.norm((sk1 - sk0) - (bv1[idx] - bv0[idx]), axis=1)
    waist = slice(0, SKIRT_COLUMNS)
    assert np.median(gap[waist]) < 0.005 and gap[waist].max() < 0.03  # held at the waist
    assert gap[hem].max() > 0.08, gap[hem].max()
    # ... and does not go through the raised thigh.
    _, d_body = _nearest(sk1[hem], bv1)
    assert np.median(d_body) > 0.005
    # The ponytail: its root turns with the head, its tip hangs towards the floor.
    nod = rest.clone()
    nod[0, names.index("head")] = torch.tensor([0.6, 0.0, 0.0])
    out0, out1 = body.pose(rest, backend="torch"), body.pose(nod, backend="torch")
    T0, T1 = out0.transforms[0].double().numpy(), out1.transforms[0].double().numpy()
    h0, h1 = dresser.pose_hair(T0, zero), dresser.pose_hair(T1, zero)
    jh = names.index("head")
    rigid = np.einsum("ab,vb->va", T1[jh, :3, :3] @ T0[jh, :3, :3].T,
                      h0 - T0[jh, :3, 3]) + T1[jh, :3, 3]
    assert np.abs(rigid[:12].mean(0) - h1[:12].mean(0)).max() < 1e-9  # its root
    assert np.linalg.norm(rigid[-1] - h1[-1]) > 0.03
    # Wrinkles at the elbow follow its bend, none when straight.
    bend = rest.clone()
    v_rest = out0.vertices[0].double().numpy()
    flat, shade0 = dresser.wrinkles(bend[0].numpy(), v_rest)
    assert np.array_equal(flat, v_rest) and (shade0 == 1).all()
    amps = []
    for angle in (0.5, 1.4):
        bend[0, names.index("lowerarm01.L")] = torch.tensor([0.0, 0.0, angle])
        v, shade = dresser.wrinkles(bend[0].numpy(), v_rest)
        amps.append((np.linalg.norm(v - v_rest, axis=1).max(), shade.min()))
    assert 0 < amps[0][0] < amps[1][0] and amps[1][1] < amps[0][1] < 1


def _bend_deg(pose, rig, joints):
    """[N] largest rotation angle (degrees) over ``joints`` (names) per frame."""
    return np.degrees(np.max([np.linalg.norm(pose[:, rig.j(j)], axis=-1) for j in joints], 0))


def test_hard_training_motion_bends_the_joints_novel_poses_lie_within(body):
    """The exercise sequence bends what the pose-dependent clothing follows (knees, hips,
    elbows, shoulders) at least as far as the novel poses do, while the A-pose turn of the
    default subject does not; and no novel pose is a copy of a training pose."""
    cfg = synth.SynthConfig.preset("hard")
    assert cfg.train_motion == "exercise" and synth.SynthConfig().train_motion == "turn"
    rig = motions.Rig(body)
    train = synth._splits(cfg, rig)["train"][0]
    turn = synth._splits(synth.SynthConfig(), rig)["train"][0]
    novel = motions.novel_poses(rig, cfg.n_novel_pose)
    groups = {"knee": ("lowerleg01.L", "lowerleg01.R"), "hip": ("upperleg01.L", "upperleg01.R"),
              "elbow": ("lowerarm01.L", "lowerarm01.R"),
              "shoulder": ("upperarm01.L", "upperarm01.R")}
    for name, joints in groups.items():
        for j in joints:  # each side on its own: a pose encoder does not mirror
            tr, nv = _bend_deg(train, rig, (j,)), _bend_deg(novel, rig, (j,))
            assert tr.max() >= nv.max(), (j, tr.max(), nv.max())
            assert _bend_deg(turn, rig, (j,)).max() < 0.5 * tr.max(), j
        # bent over many frames, not in one
        assert (_bend_deg(train, rig, joints) > 45).mean() > 0.1, name
    assert _bend_deg(train, rig, groups["knee"]).max() > 100
    assert _bend_deg(turn, rig, groups["knee"]).max() < 15  # why the turn could not serve
    # Novel poses are not training poses (limb joints, ignoring the root's yaw).
    limbs = [rig.j(j) for js in groups.values() for j in js]
    gap = np.degrees(np.linalg.norm(novel[:, None, limbs] - train[None, :, limbs],
                                    axis=-1).max(-1).min(1))
    assert np.median(gap) > 10, np.median(gap)


def _inside(v, bv, n):
    """How many points ``v`` lie behind the tangent plane of their nearest body vertex."""
    idx = np.concatenate([((v[i:i + 128, None] - bv[None]) ** 2).sum(-1).argmin(1)
                          for i in range(0, len(v), 128)])
    return int((((v - bv[idx]) * n[idx]).sum(1) < 0).sum())


def test_skirt_stays_out_of_the_body_in_a_squat(body):
    """Skinned and pushed out of the leg capsules, cloth still goes into the hips where the
    thighs meet the belly in a deep squat (and its folds reach in); the posed skirt keeps
    outside the body there."""
    dresser = Dresser(body)
    rig = motions.Rig(body)
    faces = body.faces.numpy()
    names = np.array(body.joint_names)[body.weights_idx[:, 0].numpy()]
    below = np.array([n.startswith(("upperleg", "pelvis", "root", "spine0")) for n in names])
    free = np.repeat(np.linspace(0, 1, SKIRT_RINGS), SKIRT_COLUMNS) > 0.1
    for hip, knee in ((85, 110), (95, 125), (60, 60)):
        pose = rig.zeros(1)
        for s in ("L", "R"):
            rig.add_leg(pose, s, hip=np.radians(hip), knee=np.radians(knee))
        out = body.pose(torch.as_tensor(pose, dtype=torch.float32), backend="torch")
        T = out.transforms[0].double().numpy()
        bv = out.vertices[0].double().numpy()
        sk = dresser.pose_skirt(T, out.joints[0].double().numpy(), np.zeros(3))
        n = vertex_normals(bv, faces)[below]
        bv = bv[below]
        assert _inside(sk[free], bv, n) <= 3, (hip, knee, _inside(sk[free], bv, n))
        if hip > 80:  # what the last step is for: without it, cloth inside the hips
            loose = Dresser.__new__(Dresser)
            loose.__dict__.update(dresser.__dict__, _out_of_body=lambda v, *_: v)
            sk0 = loose.pose_skirt(T, out.joints[0].double().numpy(), np.zeros(3))
            assert _inside(sk0[free], bv, n) > 20, (hip, knee)


def test_masks_carry_the_configured_errors(subject):
    dil = ero = holes = 0
    disp = []
    for split in ("train", "novel_pose"):
        err = load_subject(subject)[split].masks()
        true = load_true_masks(subject, split)
        assert err.shape == true.shape
        assert set(np.unique(err)) <= {0, 255}  # binary, a segmenter's
        for e, t in zip(err, true, strict=True):
            inside = (t >= 128).astype(np.uint8)
            d_out = cv2.distanceTransform(1 - inside, cv2.DIST_L2, 5)
            d_in = cv2.distanceTransform(inside, cv2.DIST_L2, 5)
            added = (e > 0) & (inside == 0)
            removed = (e == 0) & (inside == 1)
            assert (d_out[added] <= MASK_PX + 1).all()  # dilation up to the size
            deep = removed & (d_in > MASK_PX + 1)  # beyond the erosion: a hole
            dil += added.sum()
            ero += (removed & ~deep).sum()
            holes += deep.sum()
            boundary = cv2.morphologyEx(inside, cv2.MORPH_GRADIENT, np.ones((3, 3))).sum() / 2
            disp.append((added.sum() + (removed & ~deep).sum()) / max(boundary, 1))
    assert dil > 0 and ero > 0 and holes > 0
    assert 0.15 * MASK_PX < np.mean(disp) < MASK_PX, np.mean(disp)


def test_backdrop_behind_the_subject(subject, tmp_path, body):
    bd = cv2.cvtColor(cv2.imread(str(subject / "backdrop.png")), cv2.COLOR_BGR2RGB)
    sub = load_subject(subject)
    tm = load_true_masks(subject, "train")
    img = sub["train"].image(0)
    out = tm[0] == 0
    assert np.array_equal(img[out], bd[out])  # the static camera sees backdrop.png
    assert (img[out].min(-1) < 240).mean() > 0.9  # not white
    nv = sub["novel_view"]
    m = load_true_masks(subject, "novel_view")
    both = (m[0] == 0) & (m[1] == 0)
    assert np.abs(nv.image(0)[both].astype(int) - nv.image(1)[both]).mean() > 5  # it turns
    # An image backdrop: the PNG, resized to cover the frame.
    png = tmp_path / "wall.png"
    gy, gx = np.mgrid[0:40, 0:80]
    cv2.imwrite(str(png), np.stack([gx * 3, gy * 5, 200 - gx], -1).astype(np.uint8))
    cfg = synth.SynthConfig(size=32, n_train=1, n_test=0, n_novel_pose=0, n_novel_view=0,
                            supersample=1, texture_size=128, backdrop=str(png))
    one = synth.generate(tmp_path / "img", cfg, progress=False, body=body)
    s = load_subject(one)["train"]
    want = cv2.cvtColor(cv2.resize(cv2.imread(str(png)), (64, 32), interpolation=cv2.INTER_AREA)
                        [:, 16:48], cv2.COLOR_BGR2RGB)
    bg = s.mask(0) == 0
    assert bg.mean() > 0.5 and np.array_equal(s.image(0)[bg], want[bg])


def test_fine_texture_has_detail_that_a_coarse_uv_loses(body):
    smp, region = classify(body, 512)
    cloth = np.isin(region, (SHIRT, TROUSERS))
    rows, cols = smp.texels[cloth, 0].numpy(), smp.texels[cloth, 1].numpy()

    def loss_at_128(tex):  # on the clothes, after a round trip through a 128 x 128 UV map
        small = cv2.resize(tex, (128, 128), interpolation=cv2.INTER_AREA)
        back = cv2.resize(small, tex.shape[:2][::-1], interpolation=cv2.INTER_LINEAR)
        return np.abs(back.astype(float) - tex)[rows, cols].mean()

    plain = paint_texture(body, 512, seed=1)
    fine = paint_texture(body, 512, seed=1, fine=True)
    assert loss_at_128(fine) > 1.5 * loss_at_128(plain), (loss_at_128(fine),
                                                          loss_at_128(plain))


def test_default_subject_is_unchanged():
    # The options of the hard subject stay out of the default's metadata (so a default
    # subject made before they existed resumes, and is made again byte for byte).
    keys = {"size", "n_train", "n_test", "n_novel_pose", "n_novel_view", "motions", "seed",
            "supersample", "texture_size", "phenotype"}
    assert set(synth.SynthConfig().to_json()) == keys
    assert set(synth.SynthConfig.preset("none", pose_error=0.0).to_json()) == keys
    assert not synth.SynthConfig().hard and synth.SynthConfig(fine_texture=True).hard
    assert synth.SynthConfig(train_motion="exercise").hard
    # The default subject's training sequence is still the A-pose turn, exactly.
    body = load_anny(shape_space=False)
    cfg, rig = synth.SynthConfig(), motions.Rig(body)
    ss = np.random.SeedSequence(cfg.seed).spawn(2)[1]
    seq = motions.turn_in_place(rig, cfg.n_train + cfg.n_test, cfg.n_train,
                                np.random.default_rng(ss))
    assert np.array_equal(synth._splits(cfg, rig)["train"][0], seq[:cfg.n_train])


def test_interrupted_hard_run_resumes_to_the_same_bytes(tmp_path, subject, body,
                                                        monkeypatch):
    out = tmp_path / "r"
    synth.generate(out, HARD, progress=False, body=body, max_frames=5)
    calls = []
    real = synth.render_meshes
    monkeypatch.setattr(synth, "render_meshes",
                        lambda *a, **k: calls.append(1) or real(*a, **k))
    synth.generate(out, HARD, progress=False, body=body)
    assert len(calls) == 18 - 5
    assert _files(out) == _files(subject)
    # Another option into the same folder is refused.
    other = synth.SynthConfig(**{**HARD.__dict__, "pose_error": 2.0})
    with pytest.raises(synth.SynthError, match="other options"):
        synth.generate(out, other, progress=False, body=body)


def test_missing_truth_files_are_reported(tmp_path, subject):
    bad = tmp_path / "bad"
    shutil.copytree(subject, bad)
    (bad / "test" / TRUE_POSE_FILE).unlink()
    (bad / "train" / TRUE_MASK_DIR / "00001.png").unlink()
    with pytest.raises(DatasetError) as e:
        load_subject(bad, check_images=False)
    msg = str(e.value)
    assert f"test/{TRUE_POSE_FILE}: missing true-pose file" in msg
    assert f"train/{TRUE_MASK_DIR}" in msg and "true mask" in msg
    with pytest.raises(DatasetError, match="missing true-pose file"):
        load_true_poses(bad, "test")


@pytest.mark.parametrize("options, match", [
    ({"pose_error": -1.0}, "pose_error"), ({"pose_error": float("nan")}, "pose_error"),
    ({"garment": "cape"}, "garment"), ({"backdrop": "room.jpg"}, r"\.png"),
    ({"backdrop": "/no/such/wall.png"}, "no such file"), ({"mask_error": 20.0}, "mask_error"),
    ({"train_motion": "dance"}, "train_motion"),
])
def test_bad_options_are_named(options, match):
    with pytest.raises(ValueError, match=match):
        synth.SynthConfig(size=64, **options)
    with pytest.raises(ValueError, match="preset"):
        synth.SynthConfig.preset("extreme")


def test_cli(tmp_path, capsys):
    out = tmp_path / "cli"
    args = ["synth", "--out", str(out), "--size", "32", "--train", "2", "--test", "1",
            "--novel-pose", "0", "--novel-view", "0", "--supersample", "1", "--quiet",
            "--preset", "hard", "--garment", "none", "--no-fine-texture"]
    assert main(args) == 0
    opts = json.loads((out / "metadata.json").read_text())["generator"]["options"]
    assert opts["pose_error"] == 4.0 and opts["mask_error"] == 0.188  # 3 px at 512, scaled
    assert "garment" not in opts and "fine_texture" not in opts  # overridden off
    assert opts["train_motion"] == "exercise"
    assert main(args) == 0  # resumes: nothing left to do
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"not a png")
    assert main(["synth", "--out", str(tmp_path / "b"), "--size", "32", "--backdrop",
                 str(bad), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "--backdrop" in err and "unreadable image" in err
    assert not (tmp_path / "b").exists()  # checked before anything is written
    assert main(["synth", "--out", str(tmp_path / "c"), "--mask-error", "-1", "--quiet"]) == 2
    assert "mask_error (--mask-error)" in capsys.readouterr().err

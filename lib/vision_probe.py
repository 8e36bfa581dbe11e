"""Does the policy look? A linear probe of the hole's position in the encoder's tokens.

The diffusion loss never asks the image encoder where the hole is; it asks for the
expert's next actions. Whether the encoder has learned to see the hole anyway is the
question this probe answers, per checkpoint: encode approach-phase frames with the
checkpoint's (EMA) ResNet + patch projection, Z_img (N_patch x d_model per frame),
flatten, and fit a ridge regression to the hole's xy offset from the TCP (world frame,
mm; ground truth from 01_collect's privileged scene state, rebuilt from each episode's
seed; the policy never sees it). R^2 is measured on the dataset's validation episodes,
never fitted on. A freshly initialised encoder is the reference: random conv features
are linearly informative too, so only the gain over it says that training taught the
encoder to look.

Run:
    .venv/bin/python lib/vision_probe.py --data data/peg/dataset.npz \
        --ckpt runs/peg_sota/ckpt_*.pt [--init]
prints one line per checkpoint (step, R^2 of x and y, RMSE in mm) and, with --out,
appends them to a JSON lines file. About 20 s per checkpoint on 2 cores.

With --token z_att the probe reads the fusion's read-out instead, z_sota (eq. sota_merge),
of the window ending at each frame (its wrench and poses as in training). A frozen
encoder's tokens are the same at every step of training; z_sota is what the policy
learns to take from them, so its probe over checkpoints (03_train --keep-every) shows the
policy learning to look.

With --supervised STEPS the question changes from "has training taught the encoder to
look?" to "can this encoder see the target in these frames at all?": the encoder (of each
checkpoint, or freshly initialised with --init) is trained end to end with a linear head
on its flattened tokens to regress the same offset (MSE, AdamW, no image augmentation:
a shift would move the target in the image without changing the label), then scored on
the validation episodes. A high R^2 here and a low one in the linear probe means the
diffusion loss did not ask for the target; a low one here means the frames do not show
it to this encoder. About 1 min per 200 steps on one core.

With --labels demo-end the offset is no longer the scene's: each frame is labelled with
the demonstration's own future displacement, the TCP's xy at the demonstration's last
step (the tool seated in the target) minus its xy at that frame. That needs only the
recorded poses, as a real robot would log them, and is how every recipe in reproduce.sh
pretrains its encoder (erase's over the approach and wiping frames, `--phases 0,1`; the
connector's through --height-head). With --labels demo-contact the label is the TCP's xy
at the demonstration's first contact step (phase 1, from the F/T) minus its xy now: where
the tool touches down (tried for erase, docs/notebook/erase.md, and not kept). With
--labels demo-extent each frame has four labels, how far the demonstration's TCP will
still go in +x, +y, -x and -y (the largest and smallest of its future xy minus its xy
now): for erase, the extent of the ink left, which the outermost marks set (tried for
erase instead of demo-end, and worse: docs/notebook/erase.md, 2026-12-23 evening).
--labels demo-end-extent asks for both, six columns: the demo-end offset and the four
extents (tried for erase, and worse than demo-end alone: docs/notebook/erase.md).
"""
import argparse
import dataclasses
import json
import os
import sys

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import sota  # noqa: E402
from lib import import_stage as _stage  # noqa: E402
from lib.checkpoint import load_policy, read_checkpoint  # noqa: E402
from lib.dataset_files import source_episode  # noqa: E402
from lib.episode_files import EpisodeError  # noqa: E402
from lib.camera import target_xyz  # noqa: E402
from lib.precision import cpu_has_fast_bf16  # noqa: E402

RIDGE_LAMBDAS = (1e-1, 1e0, 1e1, 1e2, 1e3)   # chosen on a split of the training episodes
FRAME_STRIDE = 2                             # every 2nd approach frame (neighbours are near copies)


def target_positions(ds, episodes, dims=2):
    """{dataset episode index: target xy (world, m), Task.target_xyz} from each episode
    file's seed; dims=3: its xyz."""
    c = _stage("01_collect")
    files = ds.meta["episode_files"]
    out = {}
    for e in episodes:
        meta = c.load_episode(source_episode(ds.meta, ds.path, files[e]))[1]
        env = c.make_env(meta["task"], int(meta["seed"]), 8)
        env.render_enabled = False
        env.reset()
        try:
            out[e] = target_xyz(env)[:dims]  # the peg's hole, or the connector's socket
        finally:
            env.close()
    return out


def demo_end_positions(ds, episodes):
    """{dataset episode index: the TCP's xy (world, m) at the demonstration's last step}.
    A successful demonstration ends with the tool in the target (the peg's tip in the hole
    to within the 0.05 mm half clearance), so this is the target's position as the robot's
    own pose log records it: no scene state, only what a real robot writes down. The
    offset label of a frame is then the demonstration's own future displacement."""
    return {e: np.asarray(ds.tcp_pos[np.flatnonzero(ds.episode == e)[-1], :2], float)
            for e in episodes}


def demo_contact_positions(ds, episodes):
    """{dataset episode index: the TCP's xy (world, m) at the demonstration's first step
    in contact (phase >= 1, which the env sets from the F/T)}: where the tool touched
    down, from recorded poses and wrenches only. An episode that never touches keeps its
    last step."""
    out = {}
    for e in episodes:
        steps = np.flatnonzero(ds.episode == e)
        touch = steps[np.asarray(ds.phase)[steps] >= 1]
        out[e] = np.asarray(ds.tcp_pos[touch[0] if len(touch) else steps[-1], :2], float)
    return out


def demo_extent_labels(ds, episodes):
    """{dataset episode index: (steps, 4) per-step labels (m)}: from each step on, how far
    the demonstration's TCP will still go, the largest and the smallest of its future x
    and y minus its xy now, ordered (x_max, y_max, x_min, y_min) so that x and y
    alternate. A raster over a blob reaches every mark within the pad's half width, so
    the extent of what is left of the raster is the extent of the ink left, as the
    recorded poses alone say it (erase: the outermost marks are the ones a policy leaves,
    docs/notebook/erase.md, 2026-12-23 evening)."""
    out = {}
    for e in episodes:
        xy = np.asarray(ds.tcp_pos[np.flatnonzero(ds.episode == e), :2], float)
        hi = np.maximum.accumulate(xy[::-1], axis=0)[::-1]      # max over steps k..end
        lo = np.minimum.accumulate(xy[::-1], axis=0)[::-1]
        out[e] = np.c_[hi - xy, lo - xy]
    return out


def demo_end_extent_labels(ds, episodes):
    """{dataset episode index: (steps, 6) per-step labels (m)}: the demo-end offset (where
    the demonstration ends, minus the TCP's xy now) beside the four demo_extent_labels
    columns, so that one head is asked both where the wiping ends and how far it still
    reaches; x and y still alternate."""
    end, ext = demo_end_positions(ds, episodes), demo_extent_labels(ds, episodes)
    return {e: np.c_[end[e][None, :] - ds.tcp_pos[np.flatnonzero(ds.episode == e), :2], ext[e]]
            for e in episodes}


LABELS = {"demo-end": demo_end_positions, "demo-contact": demo_contact_positions,
          "demo-extent": demo_extent_labels, "demo-end-extent": demo_end_extent_labels}


def split_episodes(ds, n_train):
    """(training, validation) dataset episode indices: the validation episodes are the
    ones 02_preprocess held out (never fitted on), the training ones its first n_train
    others."""
    names = ds.meta["episode_files"]
    val_files = {os.path.basename(f) for f in ds.meta["val_episodes"]}
    val_eps = np.array([i for i, f in enumerate(names) if f in val_files])
    train_eps = np.array([i for i, f in enumerate(names) if f not in val_files])[:n_train]
    return train_eps, val_eps


def probe_frames(ds, episodes, holes, phases=(0,)):
    """The steps of `episodes` in `phases` (default: the approach) -> (step indices, target
    offsets (n, 2) in mm). holes[e] is a target xy (m), or per-step labels (steps, k) in m
    (demo_extent_labels), taken as they are."""
    idx, y = [], []
    for e in episodes:
        own = np.flatnonzero(ds.episode == e)
        steps = own[np.isin(np.asarray(ds.phase)[own], phases)][::FRAME_STRIDE]
        idx.append(steps)
        lab = np.asarray(holes[e], float)
        y.append(1000.0 * (lab[np.searchsorted(own, steps)] if lab.ndim == 2
                           else lab[None, :] - ds.tcp_pos[steps, :2]))
    return np.concatenate(idx), np.concatenate(y)


@torch.no_grad()
def encode(policy, frames, batch=64):
    feats = []
    for i in range(0, len(frames), batch):
        Z = policy.encode_frames(sota.frames_to_tensor(frames[i:i + batch]))  # (n, N_patch, d_model)
        feats.append(Z.flatten(1).float().numpy())
    return np.concatenate(feats)


def ridge_fit(X, Y, lam):
    """Closed-form ridge on standardised X (dual form: n < d here). -> predict(Xnew)."""
    mu, sd = X.mean(0), X.std(0) + 1e-6
    Xs = (X - mu) / sd
    y_mu = Y.mean(0)
    K = Xs @ Xs.T
    alpha = np.linalg.solve(K + lam * len(X) * np.eye(len(X)), Y - y_mu)
    W = Xs.T @ alpha
    return lambda Xn: ((Xn - mu) / sd) @ W + y_mu


def r2(y, yhat):
    return 1.0 - ((y - yhat) ** 2).sum(0) / ((y - y.mean(0)) ** 2).sum(0)


def _by_axis(y, yhat):
    """R^2 and RMSE (mm) of x and of y: label columns alternate x, y (an offset has one of
    each, demo_extent_labels two), each axis the mean over its columns."""
    r, rmse = r2(y, yhat), np.sqrt(((y - yhat) ** 2).mean(0))
    return ((float(r[0::2].mean()), float(r[1::2].mean())),
            (float(rmse[0::2].mean()), float(rmse[1::2].mean())))


@torch.no_grad()
def encode_z_att(policy, normalizer, ds, steps, batch=64):
    """Global step rows -> z_att (n, d_att) of the window ending at each: the image's
    summary after the fusion's attention (z_sota, eq. sota_merge; z_ca for
    cross-attention), from the frames, wrench and poses of the window as in training
    (02_preprocess.window_steps). With a frozen encoder the image tokens never change
    while the policy trains; z_sota is where training can teach the policy to look."""
    if policy.fusion == "concat":
        raise SystemExit("error: --token z_att: concatenation has no attention read-out "
                         "(use --token image)")
    pre = _stage("02_preprocess")
    local = np.asarray(ds.step)[steps]
    rows = np.stack([s - k + pre.window_steps(k, policy.cfg.T_w) for s, k in zip(steps, local)])
    f32 = lambda x: torch.from_numpy(np.ascontiguousarray(x, dtype=np.float32))
    feats = []
    for a in range(0, len(rows), batch):
        r = rows[a:a + batch]                                          # (B, T_w) rows
        uniq, inv = np.unique(r, return_inverse=True)
        Z = policy.encode_frames(sota.frames_to_tensor(ds.frames[uniq]))  # (U, N_patch, d)
        Z_img = Z[torch.from_numpy(inv.reshape(r.shape))]              # (B, T_w, N_patch, d)
        o_force = f32(normalizer.normalize("force", np.asarray(ds.force[r.ravel()]))).view(*r.shape, -1)
        o_pose = f32(normalizer.normalize("pose", np.asarray(ds.pose[r.ravel()]))).view(*r.shape, -1)
        _, aux = policy.fuse(Z_img, o_force, o_pose)
        feats.append(aux["z_att"][:, -1].float().numpy())               # the newest frame's
    return np.concatenate(feats)


def probe(policy, ds, train_eps, val_eps, holes, phases=(0,), token="image", normalizer=None):
    """Ridge probe of the target offset from the image tokens (token 'image': Z_img,
    flattened) or from the fusion's read-out (token 'z_att': encode_z_att; the windows
    need a predecessor step, so an episode's step 0 is left out)."""
    i_tr, y_tr = probe_frames(ds, train_eps, holes, phases)
    i_va, y_va = probe_frames(ds, val_eps, holes, phases)
    if token == "z_att":
        keep_tr, keep_va = np.asarray(ds.step)[i_tr] >= 1, np.asarray(ds.step)[i_va] >= 1
        i_tr, y_tr, i_va, y_va = i_tr[keep_tr], y_tr[keep_tr], i_va[keep_va], y_va[keep_va]
        norm = ds.normalizer if normalizer is None else normalizer
        X_tr, X_va = (encode_z_att(policy, norm, ds, i_tr), encode_z_att(policy, norm, ds, i_va))
    else:
        X_tr, X_va = encode(policy, ds.frames[i_tr]), encode(policy, ds.frames[i_va])
    # lambda by an inner split of the training episodes (the validation ones stay unseen)
    ep_tr = ds.episode[i_tr]
    inner = np.isin(ep_tr, train_eps[: len(train_eps) * 3 // 4])
    best = max(RIDGE_LAMBDAS, key=lambda lam: r2(y_tr[~inner], ridge_fit(
        X_tr[inner], y_tr[inner], lam)(X_tr[~inner])).mean())
    pred = ridge_fit(X_tr, y_tr, best)(X_va)
    r, rmse = _by_axis(y_va, pred)
    return dict(r2_x=r[0], r2_y=r[1], rmse_x_mm=rmse[0], rmse_y_mm=rmse[1], lam=best,
                n_train=len(i_tr), n_val=len(i_va),
                target_std_mm=float(y_va.std(0).mean()))


ENCODER_PREFIXES = ("resnet.", "patch_proj.")   # the image pathway, before any fusion


def save_encoder(policy, path):
    """The image-pathway weights, for 03_train.py --init-encoder."""
    from lib.files import atomic_torch_save
    weights = {k: v.detach().clone() for k, v in policy.state_dict().items()
               if k.startswith(ENCODER_PREFIXES)}
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    atomic_torch_save({"weights": weights, "config": dataclasses.asdict(policy.cfg)}, path)


def readout(Z, how):
    """Tokens (n, N_patch, d) -> the head's input: 'flat' keeps every patch (n, N_patch*d);
    'mean' averages them (n, d), which is what SO-TA's read-out reduces to when its OT
    weights are uniform (eq. sota_merge with gamma one-hot): the target's position
    survives only if the encoder writes it into the features themselves."""
    Z = torch.as_tensor(Z)
    return Z.mean(1) if how == "mean" else Z.flatten(1)


class HeightHead(torch.nn.Module):
    """A linear head whose weights are affine in the TCP's height h (standardised):
    offset = W0 z + h W1 z + b. Seen from an off-axis wrist camera, one image position
    means a world offset that grows with the depth below the camera, so the offset is
    about (a + b h) times the target's image coordinate: a plain linear head on z alone
    must guess h, and the encoder learns what guess it can (the connector's x, R^2 0.1-0.5;
    diagnostics/parallax.py). With h given to the head, z only has to say where the
    target is in the image. The policy knows h too (02_preprocess --extra height)."""

    def __init__(self, d, with_height=True, n_out=2):
        super().__init__()
        self.w0 = torch.nn.Linear(d, n_out)    # without the height: the plain linear head
        self.w1 = torch.nn.Linear(d, n_out, bias=False) if with_height else None

    def forward(self, z, h):
        return self.w0(z) if self.w1 is None else self.w0(z) + h[:, None] * self.w1(z)


def supervised_probe(policy, ds, train_eps, val_eps, holes, steps, batch=32, lr=3e-4, seed=0,
                     save=None, how="flat", phases=(0,), height_head=False):
    """Train a copy of policy's encoder + a linear head on the offset; score on val_eps;
    with save, write the trained encoder there (save_encoder). height_head: the head's
    weights are affine in the TCP's height (HeightHead)."""
    import copy
    enc = copy.deepcopy(policy).train()
    i_tr, y_tr = probe_frames(ds, train_eps, holes, phases)
    i_va, y_va = probe_frames(ds, val_eps, holes, phases)
    y_mu, y_sd = y_tr.mean(0), y_tr.std(0) + 1e-6
    # the TCP's height (world z, m), standardised on the training frames (HeightHead)
    z_tr, z_va = ds.tcp_pos[i_tr, 2], ds.tcp_pos[i_va, 2]
    h_mu, h_sd = z_tr.mean(), z_tr.std() + 1e-9
    h_tr = torch.tensor((z_tr - h_mu) / h_sd, dtype=torch.float32)
    h_va = torch.tensor((z_va - h_mu) / h_sd, dtype=torch.float32)
    with torch.no_grad():
        tok_shape = enc.encode_frames(sota.frames_to_tensor(ds.frames[i_tr[:2]])).shape[1:]
    d = readout(torch.zeros(1, *tok_shape), how).shape[1]
    head = HeightHead(d, with_height=height_head, n_out=y_tr.shape[1])
    params = [q for q in enc.parameters() if q.requires_grad] + list(head.parameters())
    opt = torch.optim.AdamW(params, lr=lr, weight_decay=1e-4)
    g = np.random.default_rng(seed)
    yt = torch.tensor((y_tr - y_mu) / y_sd, dtype=torch.float32)
    # bf16 autocast only where the CPU has bf16 hardware (03_train's rule): without AMX
    # or AVX-512 BF16 torch emulates it, many times slower than fp32
    fast_bf16 = cpu_has_fast_bf16()
    from tqdm import tqdm
    bar = tqdm(range(int(steps)), desc="supervised encoder", unit="step", mininterval=2.0)
    for k in bar:
        b = g.integers(0, len(i_tr), batch)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=fast_bf16):
            z = readout(enc.encode_frames(sota.frames_to_tensor(ds.frames[i_tr[b]])), how)
        loss = torch.nn.functional.mse_loss(head(z.float(), h_tr[b]), yt[b])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if k % 50 == 0:
            bar.set_postfix(loss=f"{loss.item():.3f}")     # the normalised offset's MSE
    bar.close()
    enc.eval()
    if save:
        save_encoder(enc, save)
    with torch.no_grad():
        Z = encode(enc, ds.frames[i_va]).reshape(len(i_va), *tok_shape)
        pred = head(readout(Z, how), h_va).numpy() * y_sd + y_mu
    r, rmse = _by_axis(y_va, pred)
    return dict(r2_x=r[0], r2_y=r[1], rmse_x_mm=rmse[0], rmse_y_mm=rmse[1], steps=int(steps),
                n_train=len(i_tr), n_val=len(i_va),
                target_std_mm=float(y_va.std(0).mean()), supervised=True)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--data", required=True, help="dataset.npz of 02_preprocess")
    p.add_argument("--ckpt", nargs="*", default=[], help="checkpoints of 03_train")
    p.add_argument("--init", action="store_true", help="also probe a freshly initialised encoder")
    p.add_argument("--init-encoder", metavar="FILE",
                   help="with --init: these image-pathway weights in the fresh policy "
                        "(a frozen-encoder recipe's step 0: its encoder, an untrained fusion)")
    p.add_argument("--train-episodes", type=int, default=80, help="episodes to fit the probe on")
    p.add_argument("--out", help="append one JSON line per checkpoint to this file")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--token", choices=("image", "z_att"), default="image",
                   help="what the linear probe reads: 'image' the encoder's patch tokens Z_img; "
                        "'z_att' the fusion's read-out of them, z_sota (eq. sota_merge) or z_ca, "
                        "of the window ending at the frame (for a frozen encoder, the part "
                        "that training changes)")
    p.add_argument("--supervised", type=int, default=0, metavar="STEPS",
                   help="train each encoder end to end on the offset for STEPS steps first "
                        "(can it see the target at all?); 0: the linear probe of frozen tokens")
    p.add_argument("--readout", choices=("flat", "mean"), default="flat",
                   help="with --supervised: the head sees every patch token (flat) or their "
                        "mean (what uniform OT weights pass on to the policy)")
    p.add_argument("--labels", choices=("scene", *LABELS), default="scene",
                   help="the offset each frame is labelled (and scored) with: 'scene' the target's "
                        "true position, rebuilt from the episode's seed (privileged); 'demo-end' the "
                        "TCP's xy at the demonstration's last step minus its xy now (the "
                        "demonstration's own future displacement, from recorded poses only); "
                        "'demo-contact' the TCP's xy at the demonstration's first contact step "
                        "minus its xy now (where it touches down); 'demo-extent' how far the "
                        "demonstration's TCP will still go in +-x and +-y from now (four columns); "
                        "'demo-end-extent' the demo-end offset beside those four (six columns)")
    p.add_argument("--phases", default="0",
                   help="comma list of the phases whose frames are labelled (0 the approach, "
                        "1 contact: erase's wiping, ...); default the approach")
    p.add_argument("--height-head", action="store_true",
                   help="with --supervised: the head's weights are affine in the TCP's height "
                        "(an off-axis camera's image offset scales with the depth; the connector)")
    p.add_argument("--save-encoder", metavar="FILE",
                   help="with --supervised and one encoder: write the trained image pathway "
                        "there (03_train.py --init-encoder FILE)")
    args = p.parse_args(argv)
    try:
        phases = tuple(int(t) for t in args.phases.split(",") if t.strip())
        assert phases
    except (ValueError, AssertionError):
        p.error(f"--phases {args.phases!r}: a comma list of phase numbers, e.g. 0,1")
    torch.set_num_threads(args.threads)
    pre = _stage("02_preprocess")
    try:
        ds = pre.load_dataset(args.data)
    except pre.PreprocessError as e:
        raise SystemExit(f"error: --data: {e}")
    train_eps, val_eps = split_episodes(ds, args.train_episodes)
    if args.supervised < 0:
        p.error(f"--supervised {args.supervised}: must be >= 0")
    if args.init_encoder and not args.init:
        p.error("--init-encoder FILE goes with --init (the fresh policy it fills)")
    if args.supervised and args.token != "image":
        p.error("--token z_att is a linear probe of a checkpoint's read-out; --supervised "
                "trains the encoder alone (--token image)")
    if args.save_encoder and (not args.supervised or len(args.ckpt) + bool(args.init) != 1):
        p.error("--save-encoder needs --supervised STEPS and exactly one encoder (--init or one --ckpt)")
    if args.save_encoder:
        # made now, not after the training: a path that cannot be written fails at once
        try:
            os.makedirs(os.path.dirname(os.path.abspath(args.save_encoder)), exist_ok=True)
        except OSError as e:
            raise SystemExit(f"error: --save-encoder {args.save_encoder}: {e.strerror}")
    eps = np.r_[train_eps, val_eps]
    try:
        holes = target_positions(ds, eps) if args.labels == "scene" else LABELS[args.labels](ds, eps)
    except EpisodeError as e:     # --labels scene rebuilds each scene from its episode file
        raise SystemExit(f"error: --data {args.data}: {e}")
    jobs = []
    if args.init:
        ckpt0 = read_checkpoint(args.ckpt[0])[0] if args.ckpt else None
        cfg = sota.Config.from_dict(ckpt0["config"]) if ckpt0 else sota.PRESETS["quick"]
        torch.manual_seed(0)
        fresh = sota.Policy(cfg, fusion=ckpt0["fusion"] if ckpt0 else "sota")
        if args.init_encoder:
            from lib.run_files import TrainError, load_encoder
            try:
                load_encoder(fresh, args.init_encoder)
            except TrainError as e:
                raise SystemExit(f"error: {e}")
        jobs.append(("init" + (f"+{args.init_encoder}" if args.init_encoder else ""), 0,
                     fresh.eval(), ds.normalizer))
    for path in args.ckpt:
        policy, normalizer, ckpt = load_policy(path, device="cpu", use_ema=True)
        jobs.append((path, int(ckpt["step"]), policy.eval(), normalizer))
    for name, step, policy, normalizer in jobs:
        fit = (supervised_probe(policy, ds, train_eps, val_eps, holes, args.supervised, phases=phases,
                                save=args.save_encoder, how=args.readout,
                                height_head=args.height_head)
               if args.supervised else probe(policy, ds, train_eps, val_eps, holes, phases,
                                             token=args.token, normalizer=normalizer))
        res = dict(ckpt=name, step=step, readout=args.readout if args.supervised else "flat",
                   token="image" if args.supervised else args.token,
                   labels=args.labels, height_head=bool(args.supervised and args.height_head), **fit)
        print(f"{name}: step {step}  R2 x {res['r2_x']:.3f} y {res['r2_y']:.3f}  RMSE "
              f"{res['rmse_x_mm']:.2f} / {res['rmse_y_mm']:.2f} mm (target std "
              f"{res['target_std_mm']:.2f} mm, {res['n_val']} val frames)", flush=True)
        if args.out:
            with open(args.out, "a") as f:
                f.write(json.dumps(res) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())

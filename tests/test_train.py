"""Tests of 03_train.py on a tiny synthetic dataset (32 px, 4 episodes) and a tiny model.

Run: .venv/bin/python -m pytest -q tests/test_train.py   (about a minute on 2 cores)

Independent references: the EMA formula of Diffusion Policy evaluated by hand on the
recorded weight trajectory, np.pad(mode="edge") + slicing for the shift augmentation,
the closed-form warm-up/cosine schedule, an uninterrupted run for resume, a fresh
process for checkpoint loading.
"""
import importlib
import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
from lib import checkpoint as ck
from synthetic import synthetic_dataset

tr = importlib.import_module("03_train")
pre = importlib.import_module("02_preprocess")
sota = importlib.import_module("sota")

# resnet_width >= 16: torch 2.13's CPU GroupNorm backward on channels_last tensors with
# fewer than 16 channels corrupts the heap on AVX-512 machines (seen here; width 8 crashes).
TINY = {"image_size": 32, "resnet_width": 16, "d_model": 32, "d_att": 16,
        "unet_dims": [32, 64], "d_step": 16, "n_heads": 2}


def tiny_cfg():
    return sota.Config.from_dict({**sota.dataclasses.asdict(sota.Config()), **TINY})


def tiny_tcfg(**kw):
    base = dict(epochs=1, samples_per_epoch=1000, batch_size=16, run_len=8, lr=3e-3,
                warmup_steps=3, n_draws=4, log_every=5, ckpt_every=1000, val_pairs_max=32)
    base.update(kw)
    return tr.TrainConfig(**base)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """4 synthetic episodes of 40 steps at 32 px -> dataset.npz (1 episode held out)."""
    return synthetic_dataset(tmp_path_factory.mktemp("train_data"), 4, T=40, image_size=32,
                             val_frac=0.25, seed=0)


@pytest.fixture(scope="module")
def trained(data, tmp_path_factory):
    """60 steps of the tiny model (shared by the loss, load and bad-checkpoint tests)."""
    out = str(tmp_path_factory.mktemp("run") / "tiny")
    # total 1000 steps, stopped after 60: the lr stays near its peak for the whole test
    res = tr.train(data, out, fusion="sota", cfg=tiny_cfg(), tcfg=tiny_tcfg(),
                   steps=1000, stop_after=60, threads=1, progress=False)
    return out, res


def read_metrics(run):
    with open(os.path.join(run, tr.METRICS_NAME)) as f:
        return [json.loads(line) for line in f]


# --------------------------------------------------------------------------- training
@pytest.mark.slow
def test_loss_falls(trained):
    run, res = trained
    rows = read_metrics(run)
    assert [r["step"] for r in rows] == list(range(5, 61, 5))
    first, last = rows[0], rows[-1]
    # from ~1 (an untrained eps-predictor) to clearly lower within 60 steps (measured:
    # val 1.00 -> 0.75, train 1.07 -> 0.72)
    assert last["val_loss"] < 0.88 * first["val_loss"], (first, last)
    assert last["loss"] < 0.88 * first["loss"], (first, last)
    assert all(math.isfinite(r["loss"]) and r["samples_per_s"] > 0 for r in rows)
    assert res["step"] == 60 and res["total_steps"] == 1000


def test_ema_matches_formula(data, tmp_path):
    """e_1 = w_1; e_k = d_{k-1} e_{k-1} + (1 - d_{k-1}) w_k, d_j = min(0.9999, 1-(1+j)^-0.75)."""
    cfg = tiny_cfg()
    traj = []

    def record(step, policy, ema):
        traj.append(([p.detach().clone() for p in policy.parameters()],
                     [p.detach().clone() for p in ema.model.parameters()]))

    tr.train(data, str(tmp_path / "ema"), cfg=cfg, tcfg=tiny_tcfg(), steps=4,
             threads=1, progress=False, callback=record)
    assert len(traj) == 4
    ref = [w.clone() for w in traj[0][0]]      # decay(0) = 0: the first update copies
    for k, (w, e) in enumerate(traj):
        if k > 0:
            d = min(cfg.ema_max, 1.0 - (1.0 + k) ** -cfg.ema_power)
            ref = [d * r + (1 - d) * wi for r, wi in zip(ref, w)]
        for r, ei in zip(ref, e):
            torch.testing.assert_close(ei, r, rtol=1e-5, atol=1e-7)
    # and the EMA is not just the model
    assert any(not torch.equal(a, b) for a, b in zip(traj[-1][0], traj[-1][1]))


def _state(run):
    return torch.load(os.path.join(run, ck.CKPT_NAME), map_location="cpu", weights_only=True)


@pytest.mark.slow
def test_resume_is_exact(data, tmp_path):
    kw = dict(fusion="ca", mask=("pose",), cfg=tiny_cfg(), tcfg=tiny_tcfg(log_every=2),
              steps=8, threads=1, progress=False)
    a, b = str(tmp_path / "a"), str(tmp_path / "b")
    tr.train(data, a, **kw)                                   # uninterrupted: 8 steps
    tr.train(data, b, stop_after=4, **kw)                     # "killed" after 4 ...
    assert _state(b)["step"] == 4
    with open(os.path.join(b, tr.METRICS_NAME), "a") as f:    # ... lines a kill leaves
        f.write(json.dumps({"step": 6, "loss": 9.0}) + "\n" + '{"step": 7, "lo')
    with pytest.raises(tr.TrainError, match="--resume"):
        tr.train(data, b, **kw)                               # refuses to overwrite
    tr.train(data, b, resume=True, **kw)                      # ... and resumed to 8
    sa, sb = _state(a), _state(b)
    assert sa["step"] == sb["step"] == 8
    for key in ("model", "ema"):
        assert sa[key].keys() == sb[key].keys()
        for name in sa[key]:
            assert torch.equal(sa[key][name], sb[key][name]), (key, name)
    opt_a, opt_b = sa["optimizer"]["state"], sb["optimizer"]["state"]
    assert all(torch.equal(opt_a[i]["exp_avg_sq"], opt_b[i]["exp_avg_sq"]) for i in opt_a)
    ma, mb = read_metrics(a), read_metrics(b)
    assert [r["step"] for r in mb] == [2, 4, 6, 8]
    for ra, rb in zip(ma, mb):
        assert ra["loss"] == rb["loss"] and ra["val_loss"] == rb["val_loss"]
    assert os.path.exists(os.path.join(b, tr.CURVE_NAME))
    meta = json.load(open(os.path.join(b, ck.META_NAME)))
    assert meta["step"] == 8 and meta["info"]["fusion"] == "ca"
    assert meta["info"]["mask"] == ["pose"]


def _window_inputs(data):
    ds = pre.load_dataset(data)
    maker = tr.BatchMaker(ds, ds.normalizer)
    return maker.make(np.asarray(ds.val_pairs[:4]))


SAMPLE_SCRIPT = r"""
import importlib, sys, numpy as np, torch
torch.set_num_threads(1)
sys.path.insert(0, sys.argv[1])
from lib.checkpoint import load_policy
policy, normalizer, ckpt = load_policy(sys.argv[2])
assert "03_train" not in sys.modules, "loading a checkpoint imported the trainer"
tr = importlib.import_module("03_train"); pre = importlib.import_module("02_preprocess")
ds = pre.load_dataset(sys.argv[3])
b = tr.BatchMaker(ds, normalizer).make(np.asarray(ds.val_pairs[:4]))
noise = torch.from_numpy(np.load(sys.argv[4]))
with torch.no_grad():
    Z_fused, _ = policy.fuse(policy.encode_frames(b.img)[b.inv], b.force, b.pose)
    a = policy.sample(Z_fused, n_infer=5, noise=noise)
np.save(sys.argv[5], a.numpy())
print(ckpt["step"], ckpt["fusion"])
"""


@pytest.mark.slow
def test_checkpoint_reloads_in_fresh_process(data, trained, tmp_path):
    run, res = trained
    torch.set_num_threads(1)
    ema_policy = res["ema"].model.eval()
    b = _window_inputs(data)
    noise = torch.randn(4, 16, 10, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        Z_fused, _ = ema_policy.fuse(ema_policy.encode_frames(b.img)[b.inv], b.force, b.pose)
        want = ema_policy.sample(Z_fused, n_infer=5, noise=noise).numpy()
    np.save(tmp_path / "noise.npy", noise.numpy())
    out = subprocess.run([sys.executable, "-c", SAMPLE_SCRIPT, ROOT, run, data,
                          str(tmp_path / "noise.npy"), str(tmp_path / "a.npy")],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.split()[-2:] == ["60", "sota"]
    got = np.load(tmp_path / "a.npy")
    assert got.shape == (4, 16, 10) and np.all(np.abs(got) <= 1.0)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-6)
    # the raw (non-EMA) weights are also stored and differ from the EMA ones
    raw, normalizer, ckpt = ck.load_policy(run, use_ema=False)
    assert any(not torch.equal(p, q) for p, q in zip(raw.parameters(), ema_policy.parameters()))
    assert normalizer.to_dict() == pre.load_dataset(data).normalizer.to_dict()
    for key in ("schema_version", "config", "fusion", "mask", "stats", "feature_layout",
                "task", "image_size", "step"):
        assert key in ckpt
    assert ckpt["image_size"] == 32 and ckpt["task"] == "peg"


@pytest.mark.slow
def test_a_policy_read_twice_is_read_once_until_the_file_changes(trained, tmp_path):
    """load_policy reuses its last read of an unchanged file (an evaluation reads its
    checkpoint in run() and in each worker); a replaced file is read again, the copy
    handed out is the caller's to change, and training's own reads keep the optimiser."""
    import shutil
    run, _ = trained
    path = str(tmp_path / ck.CKPT_NAME)
    shutil.copy(os.path.join(run, ck.CKPT_NAME), path)
    p1, _, c1 = ck.load_policy(path)
    assert "optimizer" not in c1 and "optimizer" in ck.read_checkpoint(path)[0]
    c1["config"]["d_model"] = -1                          # a caller's edit stays its own
    c1.pop("ema")
    p2, _, c2 = ck.load_policy(path)
    assert c2["ema"] is ck._LAST_READ["ckpt"]["ema"]       # from memory, not the file
    assert c2["config"]["d_model"] == tiny_cfg().d_model
    assert all(torch.equal(a, b) for a, b in zip(p1.state_dict().values(),
                                                 p2.state_dict().values()))
    # replaced (as a training writes it: a new file renamed over the old): read again
    raw = ck.read_checkpoint(path)[0]
    raw["ema"] = {k: torch.zeros_like(v) if v.is_floating_point() else v
                  for k, v in raw["ema"].items()}
    torch.save(raw, path + ".tmp")
    os.replace(path + ".tmp", path)
    p3, _, c3 = ck.load_policy(path)
    assert c3["ema"] is not c2["ema"]
    assert all(not p.any() for p in p3.parameters())


@pytest.mark.slow
def test_ddp_two_gloo_processes(data, tmp_path):
    out = str(tmp_path / "ddp")
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node",
           "2", os.path.join(ROOT, "03_train.py"), "--data", data, "--out", out,
           "--steps", "3", "--batch-size", "16", "--log-every", "3", "--threads", "1",
           "--model-json", json.dumps(TINY), "--no-progress"]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=180, env=env, cwd=ROOT)
    assert r.returncode == 0, r.stderr[-3000:]
    state = _state(out)
    assert state["step"] == 3
    assert state["info"]["world_size"] == 2 and state["info"]["ddp_weights_in_sync"] is True
    rows = read_metrics(out)
    assert [row["step"] for row in rows] == [3] and math.isfinite(rows[0]["loss"])


# --------------------------------------------------------------------------- pieces
def test_sampler_draws_runs_of_consecutive_windows(data):
    ds = pre.load_dataset(data)
    s = tr.RunSampler(ds.train_pairs, ds.obs_idx, ds.episode, run_len=8, seed=3)
    b1, b2 = s.batch(7, 16), s.batch(7, 16)
    assert np.array_equal(b1, b2) and not np.array_equal(b1, s.batch(8, 16))
    assert len(b1) == 16 and set(b1) <= set(ds.train_pairs.tolist())
    runs = s.runs(7, 16)
    assert np.array_equal(np.concatenate(runs), b1)
    for run in runs:
        newest = ds.obs_idx[run, -1]
        assert 1 <= len(run) <= 8
        assert np.all(np.diff(newest) == 1)                    # consecutive windows
        assert len(set(ds.episode[newest])) == 1               # of one episode
    # runs share frames: far fewer than 16 * T_w distinct frames
    assert len(np.unique(ds.obs_idx[b1])) <= len(runs) * (8 + 8 - 1) < 16 * 8
    other_rank = tr.RunSampler(ds.train_pairs, ds.obs_idx, ds.episode, 8, seed=3, rank=1)
    assert not np.array_equal(other_rank.batch(7, 16), b1)


def test_sampler_is_uniform_over_windows(data):
    """Every window, the first and last of an episode included, is drawn equally often
    (runs starting at the first pair only would draw the edge windows 1/8 as often)."""
    ds = pre.load_dataset(data)
    s = tr.RunSampler(ds.train_pairs, ds.obs_idx, ds.episode, run_len=8, seed=0)
    counts = np.bincount(np.concatenate([s.batch(k, 32) for k in range(2000)]),
                         minlength=len(ds.obs_idx))[ds.train_pairs]
    mean = counts.mean()                                       # ~930 per window
    assert np.all(np.abs(counts - mean) < 0.15 * mean), (counts.min(), counts.max(), mean)


def test_batch_gathers_distinct_frames(data):
    ds = pre.load_dataset(data)
    maker = tr.BatchMaker(ds, ds.normalizer)
    pairs = np.asarray(ds.train_pairs[:8])
    b = maker.make(pairs)
    frames = torch.from_numpy(np.asarray(ds.frames[ds.obs_idx[pairs]]))  # (B, T_w, H, W, 3)
    rebuilt = (b.img[b.inv].permute(0, 1, 3, 4, 2) * 255).round().to(torch.uint8)
    assert torch.equal(rebuilt, frames)
    assert b.img.is_contiguous(memory_format=torch.channels_last)
    ref_force = ds.normalizer.normalize("force", ds.force[ds.obs_idx[pairs]])
    np.testing.assert_allclose(b.force.numpy(), ref_force, rtol=1e-6, atol=1e-6)
    ref_act = ds.normalizer.normalize("action", ds.action[ds.act_idx[pairs]])
    np.testing.assert_allclose(b.actions.numpy(), ref_act, rtol=1e-6, atol=1e-6)
    # gradient-accumulation chunks hold the same windows
    parts = list(b.split(3))
    assert [len(p) for p in parts] == [3, 3, 2]
    assert torch.equal(torch.cat([p.img[p.inv] for p in parts]), b.img[b.inv])


def test_random_shift_is_edge_pad_and_crop():
    rng = np.random.default_rng(0)
    x = rng.integers(0, 256, size=(5, 12, 10, 3), dtype=np.uint8)
    out = tr.random_shift(torch.from_numpy(x), 4, np.random.default_rng(1)).numpy()
    d = np.random.default_rng(1).integers(-4, 5, size=(5, 2))   # the same draws
    for u in range(5):
        padded = np.pad(x[u], ((4, 4), (4, 4), (0, 0)), mode="edge")
        dy, dx = d[u] + 4
        np.testing.assert_array_equal(out[u], padded[dy:dy + 12, dx:dx + 10])


def test_lr_schedule_closed_form():
    t = tr.TrainConfig(epochs=1, samples_per_epoch=1, batch_size=1, run_len=1, lr=1e-3,
                       warmup_steps=10)
    assert tr.lr_at(0, t, 110) == pytest.approx(1e-4)
    assert tr.lr_at(9, t, 110) == pytest.approx(1e-3)
    assert tr.lr_at(10, t, 110) == pytest.approx(1e-3)
    assert tr.lr_at(60, t, 110) == pytest.approx(0.5e-3)
    assert tr.lr_at(109, t, 110) == pytest.approx(1e-3 * 0.5 * (1 + math.cos(math.pi * 0.99)))


# --------------------------------------------------------------------------- bad input
def _main_error(argv, capsys=None):
    with pytest.raises(SystemExit) as e:
        tr.main(argv)
    return e.value.code


def test_missing_dataset(tmp_path):
    code = _main_error(["--data", str(tmp_path / "nope.npz"), "--out", str(tmp_path / "r")])
    assert isinstance(code, str) and code.startswith("error:") and "nope.npz" in code
    assert "\n" not in code


def test_layout_mismatch(data, tmp_path):
    base = ["--data", data, "--out", str(tmp_path / "r"), "--threads", "1", "--steps", "1"]
    code = _main_error(base + ["--model-json", json.dumps({**TINY, "d_force": 8})])
    assert code.startswith("error:") and "d_force" in code and "9" in code and "8" in code
    code = _main_error(base + ["--model-json", json.dumps({**TINY, "T_w": 4})])
    assert code.startswith("error:") and "T_w" in code
    code = _main_error(base + ["--model-json", json.dumps({**TINY, "image_size": 80})])
    assert code.startswith("error:") and "image_size" in code and "80" in code
    code = _main_error(base + ["--model-json", '{"d_modle": 3}'])
    assert code.startswith("error:") and "d_modle" in code
    assert not os.path.exists(os.path.join(tmp_path, "r", ck.CKPT_NAME))


def test_the_presets_model_takes_the_datasets_windows(tmp_path):
    """A dataset built with other windows (02_preprocess --T-w 3 --T-h 8) gives the
    preset's model those T_w and T_h, as it gives it the image size; an explicit config
    that says otherwise is refused (test_layout_mismatch)."""
    from lib.run_files import dataset_and_config
    path = synthetic_dataset(tmp_path, 2, T=30, image_size=32, val_frac=0.5, seed=0,
                             T_w=3, T_h=8)
    preset = sota.PRESETS["quick"]
    assert (preset.T_w, preset.T_h) == (8, 16)
    _, cfg = dataset_and_config(path, preset, fit_to_data=True)
    assert (cfg.T_w, cfg.T_h, cfg.image_size) == (3, 8, 32)
    with pytest.raises(tr.TrainError, match="T_w"):
        dataset_and_config(path, sota.Config.from_dict({**sota.dataclasses.asdict(preset),
                                                        "image_size": 32}), fit_to_data=False)
    # the command line likewise: --model-json without T_w / T_h takes the dataset's
    args = tr.build_parser().parse_args(["--data", path, "--out", str(tmp_path / "r"),
                                         "--model-json", json.dumps(TINY)])
    cfg, _ = tr.configs_from_args(args)
    assert (cfg.T_w, cfg.T_h, cfg.image_size) == (3, 8, 32)


def test_unknown_fusion_and_mask(data, tmp_path, capsys):
    base = ["--data", data, "--out", str(tmp_path / "r")]
    assert _main_error(base + ["--fusion", "transformer"]) == 2
    assert "invalid choice" in capsys.readouterr().err
    code = _main_error(base + ["--mask", "torque"])
    assert code.startswith("error:") and "torque" in code
    assert tr.parse_mask("pose,force") == ("force", "pose") and tr.parse_mask("none") == ()
    with pytest.raises(tr.TrainError):
        tr.train(data, str(tmp_path / "r"), fusion="mlp", cfg=tiny_cfg())


def test_bad_checkpoints(trained, tmp_path):
    run, _ = trained
    state = _state(run)
    state["schema_version"] = 99
    other = str(tmp_path / "other.pt")
    torch.save(state, other)
    with pytest.raises(ck.CheckpointError, match="schema_version 99"):
        ck.load_policy(other)
    state["schema_version"] = ck.SCHEMA_VERSION
    state["feature_layout"] = dict(state["feature_layout"], d_force=7)
    torch.save(state, other)
    with pytest.raises(ck.CheckpointError, match="d_force"):
        ck.load_policy(other)
    bad = tmp_path / "corrupt.pt"
    bad.write_bytes(b"this is not a checkpoint" * 10)
    with pytest.raises(ck.CheckpointError, match="not a readable checkpoint"):
        ck.load_policy(str(bad))
    with pytest.raises(ck.CheckpointError, match="no such checkpoint"):
        ck.load_policy(str(tmp_path / "missing.pt"))
    with open(os.path.join(run, ck.CKPT_NAME), "rb") as f:     # truncated by a crash
        (tmp_path / "cut.pt").write_bytes(f.read()[:5000])
    with pytest.raises(ck.CheckpointError, match="not a readable checkpoint"):
        ck.load_policy(str(tmp_path / "cut.pt"))


@pytest.mark.slow
def test_bench_counts_what_a_training_step_does(data, capsys, tmp_path):
    """tools/bench.py train describes the step 03_train runs: the distinct frames per batch
    are those of the sampler's runs for the timed steps, the parameters those of the model
    the flags ask for, and the FLOPs of forward + backward lie between 2x and 3x those of
    the forward pass alone (each matmul and convolution: one product forward, one or two
    backward)."""
    from torch.utils.flop_counter import FlopCounterMode
    from tools import bench
    bench.main(["train", "--timed", "2", "--data", data, "--batch-size", "16", "--threads", "1",
                "--fp32", "--model-json", json.dumps(TINY)])
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert res["batch_size"] == 16 and res["steps"] == 2 and res["precision"] == "torch.float32"
    ds = pre.load_dataset(data)
    tcfg = tr.TRAIN_PRESETS["quick"]
    sampler = tr.RunSampler(ds.train_pairs, ds.obs_idx, ds.episode, tcfg.run_len, tcfg.seed)
    # the timed steps are 100 and 101; the FLOPs are counted on the warm-up step 0
    distinct = [len(np.unique(ds.obs_idx[sampler.batch(step, 16)])) for step in (100, 101)]
    assert res["distinct_frames_mean"] == np.mean(distinct)
    policy = sota.Policy(tiny_cfg())
    assert res["n_params"] == sum(p.numel() for p in policy.parameters())
    b = tr.BatchMaker(ds, ds.normalizer).make(sampler.batch(0, 16))
    fc = FlopCounterMode(display=False)
    with fc, torch.no_grad():
        tr.PolicyLoss(policy)(b.img, b.inv, b.force, b.pose, b.actions)
    forward = fc.get_total_flops()
    assert 2 * forward < res["flops_per_step"] <= 3 * forward, (res["flops_per_step"], forward)
    # the frozen-encoder recipe with its feature cache: no ResNet in the step, so fewer
    # FLOPs than the ResNet's forward alone would leave
    vp = importlib.import_module("lib.vision_probe")
    enc = str(tmp_path / "enc.pt")
    vp.save_encoder(policy, enc)
    bench.main(["train", "--timed", "2", "--data", data, "--batch-size", "16", "--threads", "1",
                "--fp32", "--model-json", json.dumps(TINY), "--init-encoder", enc,
                "--freeze-encoder", "--feature-cache", "2"])
    cached = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    with fc, torch.no_grad():
        policy.encode_frames(b.img)
    resnet = fc.get_total_flops()
    assert cached["feature_cache"] == 2 and cached["feature_cache_build_s"] > 0
    assert cached["flops_per_step"] <= res["flops_per_step"] - resnet


def test_cpu_mixed_precision_is_bf16_where_the_cpu_has_it_and_sinkhorn_stays_fp32():
    cpu = torch.device("cpu")
    dtype, amp, scaler = tr.mixed_precision(cpu)
    assert scaler is None
    assert tr.mixed_precision(cpu, enabled=False)[0] is None          # --fp32
    if not tr.cpu_has_fast_bf16():
        assert dtype is None
        pytest.skip("this CPU has no bf16 hardware: fp32 is the right choice")
    assert dtype == torch.bfloat16
    g = torch.Generator().manual_seed(0)
    cost = -torch.rand(6, 2, 25, generator=g)
    gamma = torch.softmax(torch.randn(6, 2, generator=g), -1)
    beta = torch.full((25,), 1 / 25)
    ref = sota.sinkhorn(cost.double(), gamma.double(), beta.double(), 0.2, 5)
    with amp():
        a = torch.randn(8, 8) @ torch.randn(8, 8)                      # autocast is on
        Pi = sota.sinkhorn(cost, gamma, beta, 0.2, 5)
    assert a.dtype == torch.bfloat16 and Pi.dtype == torch.float32
    # sinkhorn computes in float32 whatever its inputs (its information sits in the
    # kernel's tail): under autocast it gives the plan of the plain call
    torch.testing.assert_close(Pi.double(), ref.double(), atol=1e-6, rtol=1e-5)


def test_freeze_encoder_keeps_the_loaded_weights_and_trains_the_rest(data, tmp_path):
    """--init-encoder FILE --freeze-encoder: after training steps, every tensor from
    the file is bit-identical to the file's, in the weights and in the EMA (which copies
    frozen weights: d e + (1 - d) w of equal values is not w in floating point), while
    the other parameters have moved;
    without --init-encoder the flag is refused."""
    vp = importlib.import_module("lib.vision_probe")
    torch.manual_seed(5)
    src = sota.Policy(tiny_cfg(), fusion="sota")
    enc = str(tmp_path / "enc.pt")
    vp.save_encoder(src, enc)
    res = tr.train(data, str(tmp_path / "frozen"), cfg=tiny_cfg(), tcfg=tiny_tcfg(), steps=3,
                   threads=1, progress=False, init_encoder=enc, freeze_encoder=True)
    want = torch.load(enc, weights_only=False)["weights"]
    got, ema = res["policy"].state_dict(), res["ema"].model.state_dict()
    for k, v in want.items():
        assert torch.equal(got[k], v), k
        assert torch.equal(ema[k], v), k      # the EMA copies a frozen weight exactly
    fresh = sota.Policy(tiny_cfg(), fusion="sota").state_dict()
    moved = [k for k, v in got.items() if k not in want and v.dtype.is_floating_point
             and not torch.equal(v, fresh[k])]
    assert len(moved) > 10
    assert res["info"]["freeze_encoder"] is True
    with pytest.raises(tr.TrainError, match="--freeze-encoder needs --init-encoder"):
        tr.train(data, str(tmp_path / "bad"), cfg=tiny_cfg(), tcfg=tiny_tcfg(), steps=1,
                 threads=1, progress=False, freeze_encoder=True)


def test_feature_cache_holds_the_frozen_encoders_tokens_and_trains_as_without(data, tmp_path,
                                                                            monkeypatch):
    """--feature-cache K: (1) each cached variant is encode_frames of the frame shifted
    by its recorded shift, rebuilt here with np.pad(mode="edge") + slicing, variant 0
    unshifted; (2) without augmentation a cached run follows the uncached run of the same
    seed (same windows, noise and tokens up to the ResNet's batch-size rounding): losses
    and weights agree to 1e-4 after 4 steps; (3) it needs --freeze-encoder, and refuses
    --mask image."""
    vp = importlib.import_module("lib.vision_probe")
    torch.manual_seed(5)
    enc = str(tmp_path / "enc.pt")
    vp.save_encoder(sota.Policy(tiny_cfg(), fusion="sota"), enc)
    ds = pre.load_dataset(data)
    pol = sota.Policy(tiny_cfg(), fusion="sota")
    tr.load_encoder(pol, enc)
    frames = np.asarray(ds.frames)
    cache = tr.FeatureCache(pol, frames, 3, 4, seed=7, chunk=50, progress=False)
    assert cache.tokens.shape[:2] == (3, len(frames)) and cache.megabytes > 0
    for k in range(3):
        rng = np.random.default_rng(tr.step_seed(7, 0, k, 3))
        d = np.zeros((len(frames), 2), int) if k == 0 else rng.integers(-4, 5, size=(len(frames), 2))
        if k:
            assert np.abs(d).max() > 0
        for u in (0, 17, len(frames) - 1):
            dy, dx = d[u]
            H, W = frames.shape[1:3]
            padded = np.pad(frames[u], ((4, 4), (4, 4), (0, 0)), mode="edge")
            ref = padded[4 + dy:4 + dy + H, 4 + dx:4 + dx + W]
            with torch.no_grad():
                Z = pol.encode_frames(sota.frames_to_tensor(torch.from_numpy(ref[None].copy())))
            torch.testing.assert_close(cache.tokens[k, u], Z[0], rtol=1e-5, atol=1e-5)
    runs = {}
    for name, fc in (("plain", 0), ("cached", 2)):
        losses = []
        res = tr.train(data, str(tmp_path / name), cfg=tiny_cfg(), steps=4, threads=1,
                       tcfg=tiny_tcfg(aug_shift_px=0, feature_cache=fc, log_every=1),
                       progress=False, init_encoder=enc, freeze_encoder=True)
        with open(tmp_path / name / tr.METRICS_NAME) as f:
            losses = [json.loads(line)["loss"] for line in f]
        runs[name] = (losses, res["policy"].state_dict(), res["val_loss"])
    assert len(runs["plain"][0]) == 4
    np.testing.assert_allclose(runs["cached"][0], runs["plain"][0], rtol=1e-4)
    np.testing.assert_allclose(runs["cached"][2], runs["plain"][2], rtol=1e-4)
    for k, v in runs["plain"][1].items():
        torch.testing.assert_close(runs["cached"][1][k], v, rtol=1e-4, atol=1e-5)
    # (4) --resume of a finished run builds no cache (reproduce.sh's later modes rerun
    # the training stage to find it done): the same weights, no token computed
    def no_cache(*a, **k):
        raise AssertionError("FeatureCache built for a finished run")
    monkeypatch.setattr(tr, "FeatureCache", no_cache)
    again = tr.train(data, str(tmp_path / "cached"), cfg=tiny_cfg(), steps=4, threads=1,
                     tcfg=tiny_tcfg(aug_shift_px=0, feature_cache=2, log_every=1),
                     progress=False, init_encoder=enc, freeze_encoder=True, resume=True)
    assert again["step"] == 4
    for k, v in runs["cached"][1].items():
        assert torch.equal(again["policy"].state_dict()[k], v), k
    monkeypatch.undo()
    with pytest.raises(tr.TrainError, match="--feature-cache needs --freeze-encoder"):
        tr.train(data, str(tmp_path / "bad"), cfg=tiny_cfg(), steps=1, threads=1,
                 tcfg=tiny_tcfg(feature_cache=1), progress=False)
    with pytest.raises(tr.TrainError, match="--mask image"):
        tr.train(data, str(tmp_path / "bad2"), cfg=tiny_cfg(), steps=1, threads=1, mask="image",
                 tcfg=tiny_tcfg(feature_cache=1), progress=False, init_encoder=enc,
                 freeze_encoder=True)


def test_start_weights_mark_the_windows_whose_history_is_the_start(data):
    """start_weights: weight for the windows whose newest observed step is one of the
    first n_start of its episode (by hand from ds.step), 1 elsewhere."""
    ds = pre.load_dataset(data)
    w = tr.start_weights(ds, 5.0, 4)
    newest = np.asarray(ds.obs_idx)[:, -1]
    ref = np.array([ds.step[k] < 4 for k in newest])
    np.testing.assert_array_equal(w > 1, ref)
    assert set(np.unique(w)) == {1.0, 5.0}
    # each episode's windows ending at steps 1, 2, 3 (step 0 is never observed)
    assert ref.sum() == 3 * len(np.unique(ds.pair_episode))


def test_keyframe_weights_mark_changing_actions_and_the_sampler_favours_them(data):
    """keyframe_weights from the actions alone: a window is marked when its chunk moves
    in xy or changes its z step; the weighted sampler then draws marked windows more
    often than their share, and weight 1 gives back the uniform sampler exactly."""
    ds = pre.load_dataset(data)
    w = tr.keyframe_weights(ds, 4.0)
    act = np.asarray(ds.action, np.float64)[np.asarray(ds.act_idx)]
    ref = (np.abs(act[:, :, :2]).max(axis=(1, 2)) > 5e-5) | (
        np.abs(np.diff(act[:, :, 2], axis=1)).max(axis=1) > 1e-4)
    np.testing.assert_array_equal(w > 1, ref)
    assert set(np.unique(w)) <= {1.0, 4.0}
    # the sampler with a known marking: every 5th window weighted 4x
    mark = np.zeros(len(ds.obs_idx), bool)
    mark[ds.train_pairs[::5]] = True
    wm = np.where(mark, 4.0, 1.0)
    share = mark[ds.train_pairs].mean()
    s = tr.RunSampler(ds.train_pairs, ds.obs_idx, ds.episode, 1, seed=1, window_weight=wm)
    drawn = np.concatenate([s.batch(k, 16) for k in range(300)])
    expected = 4 * share / (4 * share + (1 - share))       # run_len 1: exact proportions
    assert abs(mark[drawn].mean() - expected) < 0.05, (mark[drawn].mean(), expected)
    u = tr.RunSampler(ds.train_pairs, ds.obs_idx, ds.episode, 4, seed=1)
    one = tr.RunSampler(ds.train_pairs, ds.obs_idx, ds.episode, 4, seed=1,
                        window_weight=np.ones(len(ds.obs_idx)))
    assert one.p_run is not None
    np.testing.assert_allclose(one.p_run, 1.0 / len(one.p_run))
    np.testing.assert_array_equal(u.batch(3, 16), tr.RunSampler(
        ds.train_pairs, ds.obs_idx, ds.episode, 4, seed=1).batch(3, 16))


def test_two_thread_backward_is_bit_exact():
    """The same batch backpropagated four times on 2 threads gives the same gradients bit
    for bit. The frames of a batch are shared by overlapping windows, so the gradient of
    a frame's tokens is a sum over the windows that gather it; with Z[inv] that sum ran
    in a thread-dependent order (62 of the quick model's 273 gradients differed in the
    last bits, all of them in the ResNet), with index_select it does not. Quick-preset
    sizes: the tiny model's tensors are too small for the parallel path."""
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        torch.manual_seed(0)
        policy = sota.Policy(sota.Config(), "sota")
        loss_fn = tr.PolicyLoss(policy)
        U, B = 40, 16
        img = torch.rand(U, 3, 80, 80)
        inv = torch.randint(0, U, (B, 8))
        force, pose, act = torch.rand(B, 8, 9), torch.rand(B, 8, 10), torch.rand(B, 16, 10)

        def grads():
            policy.zero_grad(set_to_none=True)
            torch.manual_seed(1)
            loss_fn(img, inv, force, pose, act).backward()
            return [p.grad.clone() for p in policy.parameters()]

        ref = grads()
        for _ in range(3):
            assert all(torch.equal(a, b) for a, b in zip(ref, grads()))
    finally:
        torch.set_num_threads(threads)


# --------------------------------------------------------------------------- issue 30
def _tree_bytes(folder):
    """Every file under `folder` -> its bytes (to show that nothing was changed)."""
    out = {}
    for root, _, files in os.walk(folder):
        for f in files:
            p = os.path.join(root, f)
            out[os.path.relpath(p, folder)] = open(p, "rb").read()
    return out


def _dataset(root, task="peg", seeds=range(4)):
    from synthetic import save_synthetic_episode, synthetic_episode
    raw = os.path.join(str(root), "raw")
    os.makedirs(raw)
    for i, s in enumerate(seeds):
        a, m = synthetic_episode(seed=s, T=40, image_size=32, task=task)
        save_synthetic_episode(os.path.join(raw, f"episode_{i:05d}.npz"), a, m)
    out = os.path.join(str(root), "dataset.npz")
    pre.build_dataset(raw, out, image_size=32, val_frac=0.25, progress=False)
    return out


@pytest.mark.slow
def test_resume_refuses_another_dataset_and_accepts_a_copy(data, tmp_path, capsys):
    """Issue 30, case 1: a peg run resumed with a connector dataset (same layout, same
    sizes) or with other peg episodes is refused, naming the field, and nothing in the
    run changes; the run's own dataset copied elsewhere resumes; a checkpoint written
    before the fingerprint existed is still checked on task, layout and statistics."""
    run = str(tmp_path / "run")
    kw = dict(cfg=tiny_cfg(), tcfg=tiny_tcfg(), steps=4, threads=1, progress=False)
    tr.train(data, run, stop_after=2, **kw)
    before = _tree_bytes(run)
    connector = _dataset(tmp_path / "connector", task="connector")
    other_peg = _dataset(tmp_path / "other_peg", seeds=range(10, 14))
    argv = ["--out", run, "--resume", "--model-json", json.dumps(TINY), "--steps", "4",
            "--batch-size", "16", "--threads", "1", "--no-progress"]
    code = _main_error(["--data", connector] + argv)
    assert code == (f"error: --resume: {os.path.join(run, 'ckpt.pt')} was trained on another "
                    f"dataset than --data {connector}: task 'peg' there, 'connector' here; to "
                    f"train on this dataset, start a new run with another --out")
    code = _main_error(["--data", other_peg] + argv)
    assert "another dataset" in code and "normaliser statistics digest" in code
    assert _tree_bytes(run) == before
    assert _state(run)["dataset"] == pre.dataset_fingerprint(pre.load_dataset(data))
    # an older checkpoint (no fingerprint): refused on its task all the same
    state = _state(run)
    del state["dataset"]
    torch.save(state, os.path.join(run, ck.CKPT_NAME))
    assert "task 'peg' there, 'connector' here" in _main_error(["--data", connector] + argv)
    # ... and resumed with its own dataset, copied into another folder, with a note
    copy_dir = tmp_path / "copy"
    os.makedirs(copy_dir)
    for name in ("dataset.npz", "dataset.frames.npy"):
        (copy_dir / name).write_bytes(open(os.path.join(os.path.dirname(data), name), "rb").read())
    capsys.readouterr()
    res = tr.train(str(copy_dir / "dataset.npz"), run, resume=True, **kw)
    assert res["step"] == 4 and "cannot be compared" in capsys.readouterr().err
    assert _state(run)["dataset"] == pre.dataset_fingerprint(pre.load_dataset(data))


def test_model_json_of_wrong_type_or_range_is_one_line(data, tmp_path):
    """Issue 30, case 4: {"d_model": "big"} was a TypeError, {"n_heads": 0} a
    ZeroDivisionError; each is now one line naming --model-json and the field."""
    base = ["--data", data, "--out", str(tmp_path / "r"), "--threads", "1", "--steps", "1"]
    for over, says in (({"d_model": "big"}, "d_model='big' must be an integer >= 1"),
                       ({"n_heads": 0}, "n_heads=0 must be an integer >= 1"),
                       ({"eps_ot": -1}, "eps_ot=-1 must be a number > 0"),
                       ({"max_pool": "yes"}, "max_pool='yes' must be true or false"),
                       ({"unet_dims": "64"}, "unet_dims='64' must be a non-empty list"),
                       ({"n_heads": 3}, "divisible by n_heads=3")):
        code = _main_error(base + ["--model-json", json.dumps({**TINY, **over})])
        assert code.startswith("error: --model-json: ") and says in code and "\n" not in code
    assert not os.path.exists(tmp_path / "r")


def test_out_under_a_file_is_one_line_and_writes_nothing(data, tmp_path):
    """Issue 30, case 3 (03_train): --out some_file/run was a NotADirectoryError."""
    blocker = tmp_path / "a_file"
    blocker.write_bytes(b"keep me")
    code = _main_error(["--data", data, "--out", str(blocker / "run"), "--threads", "1",
                        "--model-json", json.dumps(TINY), "--steps", "1"])
    assert code == f"error: --out {blocker / 'run'}: {blocker} is a file, not a folder"
    assert blocker.read_bytes() == b"keep me" and os.listdir(tmp_path) == ["a_file"]


def test_truncated_or_foreign_checkpoint_message_is_whole(tmp_path):
    """Issue 30, case 5: torch's message was cut at 120 characters, mid-word; random
    bytes are named as not a torch.save file."""
    path = str(tmp_path / "ckpt.pt")
    torch.save({"schema_version": ck.SCHEMA_VERSION, "x": torch.zeros(3000)}, path)
    raw = open(path, "rb").read()
    (tmp_path / "cut.pt").write_bytes(raw[:100])
    with pytest.raises(ck.CheckpointError) as e:
        ck.read_checkpoint(str(tmp_path / "cut.pt"))
    assert str(e.value) == (f"{tmp_path / 'cut.pt'}: not a readable checkpoint (truncated or "
                            f"damaged: RuntimeError: PytorchStreamReader failed reading zip "
                            f"archive: failed finding central directory)")
    (tmp_path / "noise.pt").write_bytes(np.random.default_rng(0).bytes(2000))
    with pytest.raises(ck.CheckpointError, match=r"noise\.pt: not a readable checkpoint \(not "
                       r"a torch\.save file: its first bytes are not those of a zip archive\)$"):
        ck.read_checkpoint(str(tmp_path / "noise.pt"))


def test_a_killed_checkpoint_write_leaves_no_tmp_file_for_long(tmp_path):
    """Issue 30, case 5: a write killed before its os.replace leaves ckpt.pt.PID.tmp; the
    next write of ckpt.pt removes it (its process is gone), never a live writer's."""
    from lib.files import atomic_torch_save
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    stale = tmp_path / f"{ck.CKPT_NAME}.{dead.pid}.tmp"
    live = tmp_path / f"{ck.CKPT_NAME}.{os.getppid()}.tmp"
    other = tmp_path / f"meta.json.{dead.pid}.tmp"
    for p in (stale, live, other):
        p.write_bytes(b"half a checkpoint")
    atomic_torch_save({"step": 1}, str(tmp_path / ck.CKPT_NAME))
    assert not stale.exists() and live.exists() and other.exists()
    assert torch.load(str(tmp_path / ck.CKPT_NAME), weights_only=True) == {"step": 1}

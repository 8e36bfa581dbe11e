"""Tests of sota.py against independent references (float64 dense Sinkhorn, closed-form
schedule, oracle denoiser, Table II). Tiny configs keep the whole file to a few seconds.

Run: .venv/bin/python -m pytest -q tests/test_sota.py
"""
import dataclasses
import math
import os
import re
import shutil
import subprocess
import sys
import textwrap

import pytest
import torch
import torch.nn.functional as F

import sota

torch.set_num_threads(1)

# 32 px -> stride-2 stem, no max-pool, 3 halvings -> 2x2 grid; widths small enough for
# forward + backward in well under a second.
TINY = sota.Config(image_size=32, resnet_width=8, d_model=32, d_att=16, n_heads=2,
                   unet_dims=(16, 32, 64), d_step=16, T_w=3, T_h=8)


def _problem(n_sub=2, n_patch=49, batch=(), seed=0, dtype=torch.float64):
    """Random OT problem shaped like SO-TA's: cosine costs, softmax supply, uniform beta."""
    g = torch.Generator().manual_seed(seed)
    q = F.normalize(torch.randn(*batch, n_sub, 16, generator=g, dtype=dtype), dim=-1)
    k = F.normalize(torch.randn(*batch, n_patch, 16, generator=g, dtype=dtype), dim=-1)
    C = -(q @ k.transpose(-1, -2))
    gamma = torch.softmax(2 * torch.randn(*batch, n_sub, generator=g, dtype=dtype), -1)
    beta = torch.full((n_patch,), 1.0 / n_patch, dtype=dtype)
    return C, gamma, beta


def dense_sinkhorn_f64(C, gamma, beta, eps, tol=1e-14, max_iters=200_000):
    """Independent reference: classic scaling-form Sinkhorn (Cuturi 2013) in float64 on
    one problem, K = exp(-C/eps), u = gamma / K v, v = beta / K^T u, to convergence."""
    C, gamma, beta = C.double(), gamma.double(), beta.double()
    K = torch.exp(-C / eps)
    u, v = torch.ones_like(gamma), torch.ones_like(beta)
    for _ in range(max_iters):
        u = gamma / (K @ v)
        v = beta / (K.T @ u)
        Pi = u[:, None] * K * v[None, :]
        if (Pi.sum(1) - gamma).abs().max() < tol:
            return Pi
    raise AssertionError("reference Sinkhorn did not converge")


# ----------------------------------------------------------------------------- Sinkhorn
@pytest.mark.parametrize("eps,n_iters", [(0.2, 200), (0.05, 400), (0.01, 3000)])
def test_sinkhorn_matches_float64_dense_reference(eps, n_iters):
    for seed in range(3):
        C, gamma, beta = _problem(seed=seed)
        ref = dense_sinkhorn_f64(C, gamma, beta, eps)
        Pi = sota.sinkhorn(C.float(), gamma.float(), beta.float(), eps, n_iters)
        assert Pi.dtype == torch.float32 and torch.isfinite(Pi).all()
        assert (Pi.double() - ref).abs().max() < 1e-5
        assert (Pi.sum(-1).double() - gamma).abs().max() < 1e-4     # eq. (sota_ot) rows
        assert (Pi.sum(-2).double() - beta).abs().max() < 1e-4      # columns


def test_sinkhorn_marginal_error_at_paper_N_ot():
    """At N_ot = 5, eps_ot = 0.2 (Table I): the last update is the column update, so the
    column sums are exact (float32 rounding) and the rows carry the error. Measured max
    row error over 64 random 2x49 problems: 4.0e-3 (reported in docs/benchmarks.md)."""
    C, gamma, beta = _problem(batch=(64,), seed=1)
    Pi = sota.sinkhorn(C.float(), gamma.float(), beta.float(), 0.2, 5).double()
    row_err = (Pi.sum(-1) - gamma).abs().max().item()
    col_err = (Pi.sum(-2) - beta).abs().max().item()
    print(f"N_ot=5 eps=0.2: max row-marginal error {row_err:.2e}, column {col_err:.2e}")
    assert col_err < 1e-6
    assert 1e-6 < row_err < 1e-2          # not converged, but close
    Pi_more = sota.sinkhorn(C.float(), gamma.float(), beta.float(), 0.2, 50).double()
    assert (Pi_more.sum(-1) - gamma).abs().max() < 1e-4


def test_sinkhorn_batched_equals_loop():
    C, gamma, beta = _problem(batch=(3, 4), seed=2)
    Pi = sota.sinkhorn(C.float(), gamma.float(), beta.float(), 0.2, 5)
    for i in range(3):
        for j in range(4):
            one = sota.sinkhorn(C[i, j].float(), gamma[i, j].float(), beta.float(), 0.2, 5)
            assert torch.allclose(Pi[i, j], one, atol=1e-7)


def test_sinkhorn_small_eps_and_bf16_autocast_stay_finite_and_correct():
    C, gamma, beta = _problem(batch=(8,), seed=3)
    Pi = sota.sinkhorn(C.float(), gamma.float(), beta.float(), 0.01, 3000)
    assert torch.isfinite(Pi).all()
    assert (Pi.sum(-1).double() - gamma).abs().max() < 1e-4
    assert (Pi.sum(-2).double() - beta).abs().max() < 1e-4
    # a bf16 cost under bf16 autocast: the solver runs in float32 and returns float32.
    # (The marginals stay float32 as in SOTAAttention: bf16-rounded gamma and beta would
    # no longer carry equal mass, and then no plan meets both.)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        Pi_bf = sota.sinkhorn(C.bfloat16(), gamma.float(), beta.float(), 0.2, 100)
        Pi_bf_small = sota.sinkhorn(C.bfloat16(), gamma.float(), beta.float(), 0.01, 3000)
    for P_ in (Pi_bf, Pi_bf_small):
        assert P_.dtype == torch.float32 and torch.isfinite(P_).all()
        assert (P_.sum(-1).double() - gamma).abs().max() < 1e-4
        assert (P_.sum(-2).double() - beta).abs().max() < 1e-4
    ref = dense_sinkhorn_f64(C[0].bfloat16().double(), gamma[0], beta, 0.2)
    assert (Pi_bf[0].double() - ref).abs().max() < 1e-5


def test_sinkhorn_gradients_finite():
    C, gamma, beta = _problem(batch=(4,), seed=4, dtype=torch.float32)
    C.requires_grad_(True)
    logits = gamma.log().clone().requires_grad_(True)
    for eps in (0.2, 0.01):
        Pi = sota.sinkhorn(C, torch.softmax(logits, -1), beta, eps, 5)
        (Pi * torch.randn_like(Pi)).sum().backward()
        assert torch.isfinite(C.grad).all() and torch.isfinite(logits.grad).all()
        assert C.grad.abs().sum() > 0 and logits.grad.abs().sum() > 0
        C.grad, logits.grad = None, None


# ----------------------------------------------------------------------------- fusion
def _inputs(cfg, B=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    S = cfg.image_size
    frames = torch.rand(B, cfg.T_w, 3, S, S, generator=g)
    o_force = torch.randn(B, cfg.T_w, cfg.d_force, generator=g)
    o_pose = torch.randn(B, cfg.T_w, cfg.d_pose, generator=g)
    actions = torch.rand(B, cfg.T_h, cfg.d_action, generator=g) * 2 - 1
    return frames, o_force, o_pose, actions


def _Z_img(pol, frames):
    B, T = frames.shape[:2]
    Z = pol.encode_frames(frames.flatten(0, 1))
    return Z.view(B, T, *Z.shape[1:])


def test_zeta_is_gamma_weighted_plan_and_conditioning_is_live():
    torch.manual_seed(0)
    pol = sota.Policy(TINY, "sota")
    frames, o_force, o_pose, _ = _inputs(TINY)
    Z_img = _Z_img(pol, frames)
    with torch.no_grad():
        Z_fused, aux = pol.fuse(Z_img, o_force, o_pose)
    B, T, P = 2, TINY.T_w, TINY.N_patch
    assert Z_fused.shape == (B, T, TINY.d_model)
    assert aux["Pi"].shape == (B, T, TINY.N_sub, P) and aux["zeta"].shape == (B, T, P)
    gamma, Pi, zeta = aux["gamma"], aux["Pi"], aux["zeta"]
    assert torch.allclose(gamma.sum(-1), torch.ones(B, T), atol=1e-6)      # eq. (gamma)
    assert torch.allclose(zeta, torch.einsum("btl,btlp->btp", gamma, Pi), atol=1e-7)
    # Pi carries unit mass, so the gamma-weighted zeta sums to sum_l gamma_l (Pi 1)_l,
    # = |gamma|^2 up to the row-marginal error; the normalised weights of eq. (heatmap)
    # sum to one.
    assert torch.allclose(Pi.sum((-1, -2)), torch.ones(B, T), atol=1e-5)
    assert torch.allclose(zeta.sum(-1), (gamma * Pi.sum(-1)).sum(-1), atol=1e-6)
    assert torch.allclose(zeta.sum(-1), (gamma ** 2).sum(-1), atol=1e-2)
    assert (zeta >= 0).all()
    zeta_n = zeta / zeta.sum(-1, keepdim=True)
    assert torch.allclose(zeta_n.sum(-1), torch.ones(B, T), atol=1e-6)
    # conditioning is live: other force or pose inputs move zeta (and gamma)
    with torch.no_grad():
        zf = pol.fuse(Z_img, o_force + 1.0, o_pose)[1]["zeta"]
        zp = pol.fuse(Z_img, o_force, o_pose - 1.0)[1]["zeta"]
    assert (zf - zeta).abs().max() > 1e-4 and (zp - zeta).abs().max() > 1e-4


def test_sota_attention_against_independent_computation():
    """eq. (gamma), (cost), (sota_ot), (sota_merge) recomputed from the module's weights in
    float64 with the dense reference solver (converged: N_ot = 500)."""
    torch.manual_seed(1)
    cfg = dataclasses.replace(TINY, N_ot=500)
    att = sota.SOTAAttention(cfg)
    n, P = 3, 9
    z_fp, Z_img = torch.randn(n, cfg.d_att), torch.randn(n, P, cfg.d_model)
    with torch.no_grad():
        z_sota, aux = att(z_fp, Z_img)
        W = {k: (getattr(att, k).weight.double(), getattr(att, k).bias.double())
             for k in ("proj_qry", "proj_gamma", "proj_key", "proj_val")}
    lin = lambda k, x: x.double() @ W[k][0].T + W[k][1]
    for i in range(n):
        q = lin("proj_qry", z_fp[i]).view(cfg.N_sub, cfg.d_att)
        gamma = torch.softmax(lin("proj_gamma", z_fp[i]), -1)
        k, v = lin("proj_key", Z_img[i]), lin("proj_val", Z_img[i])
        C = -(q / q.norm(dim=-1, keepdim=True)) @ (k / k.norm(dim=-1, keepdim=True)).T
        Pi = dense_sinkhorn_f64(C, gamma, torch.full((P,), 1.0 / P, dtype=torch.float64), cfg.eps_ot)
        z_sub = Pi @ v                                          # (N_sub, d_att) messages
        ref = (gamma[:, None] * z_sub).sum(0)                   # tied merge
        assert torch.allclose(aux["gamma"][i].double(), gamma, atol=1e-6)
        assert torch.allclose(aux["Pi"][i].double(), Pi, atol=1e-6)
        assert torch.allclose(z_sota[i].double(), ref, atol=1e-5)


def test_ca_weights_are_softmax_over_patches():
    torch.manual_seed(0)
    pol = sota.Policy(TINY, "ca")
    frames, o_force, o_pose, _ = _inputs(TINY)
    with torch.no_grad():
        Z_img = _Z_img(pol, frames)
        _, aux = pol.fuse(Z_img, o_force, o_pose)
        zh = aux["zeta_heads"]                                  # (B, T_w, heads, N_patch)
        assert zh.shape[-2:] == (TINY.n_heads, TINY.N_patch)
        assert (zh > 0).all()
        assert torch.allclose(zh.sum(-1), torch.ones(zh.shape[:-1]), atol=1e-6)
        # recompute from the module's projections: softmax_p(cos / sqrt(d_head))
        a = pol.attn
        B, T = o_force.shape[:2]
        Zf, Zp = pol.force_enc(o_force), pol.pose_enc(o_pose)
        z_fp = pol.fp_proj(torch.cat([Zf, Zp], -1))
        dh = TINY.d_att // TINY.n_heads
        q = F.normalize(a.proj_qry(z_fp).view(B, T, TINY.n_heads, dh), dim=-1)
        k = F.normalize(a.proj_key(Z_img).view(B, T, TINY.N_patch, TINY.n_heads, dh), dim=-1)
        ref = torch.softmax(torch.einsum("bthd,btphd->bthp", q, k) / math.sqrt(dh), -1)
        assert torch.allclose(zh, ref, atol=1e-6)


@pytest.mark.parametrize("fusion", sota.FUSIONS)
def test_every_parameter_gets_a_gradient(fusion):
    torch.manual_seed(0)
    pol = sota.Policy(TINY, fusion)
    frames, o_force, o_pose, actions = _inputs(TINY)
    Z_fused, _ = pol.fuse(_Z_img(pol, frames), o_force, o_pose)
    loss = pol.loss(Z_fused, actions, n_draws=2, generator=torch.Generator().manual_seed(0))
    loss.backward()
    assert torch.isfinite(loss)
    missing = [n for n, p in pol.named_parameters() if p.grad is None or p.grad.abs().sum() == 0]
    assert not missing, f"no gradient for {missing}"


def test_loss_n_draws_equals_repeated_batch():
    torch.manual_seed(0)
    pol = sota.Policy(TINY, "sota")
    frames, o_force, o_pose, actions = _inputs(TINY)
    with torch.no_grad():
        Z_fused, _ = pol.fuse(_Z_img(pol, frames), o_force, o_pose)
        l3 = pol.loss(Z_fused, actions, n_draws=3, generator=torch.Generator().manual_seed(5))
        l1 = pol.loss(Z_fused.repeat_interleave(3, 0), actions.repeat_interleave(3, 0),
                      generator=torch.Generator().manual_seed(5))
    assert torch.allclose(l3, l1, atol=1e-6)


@pytest.mark.parametrize("fusion", sota.FUSIONS)
def test_masking_removes_the_modality(fusion):
    torch.manual_seed(0)
    frames, o_force, o_pose, _ = _inputs(TINY)
    for m, change in (("force", lambda f, F_, P: (f, F_ + 3, P)),
                      ("pose", lambda f, F_, P: (f, F_, P - 3)),
                      ("image", lambda f, F_, P: (1 - f, F_, P))):
        pol = sota.Policy(TINY, fusion, mask=(m,))
        with torch.no_grad():
            a = pol.fuse(_Z_img(pol, frames), o_force, o_pose)[0]
            f2, F2, P2 = change(frames, o_force, o_pose)
            b = pol.fuse(_Z_img(pol, f2), F2, P2)[0]
        assert torch.allclose(a, b, atol=1e-6), m
    with pytest.raises(ValueError):
        sota.Policy(TINY, fusion, mask=("vision",))
    # set_mask at evaluation time (04_rollout's ablations) acts like the constructor's mask
    pol = sota.Policy(TINY, fusion)
    with torch.no_grad():
        a = pol.fuse(_Z_img(pol, frames), o_force, o_pose)[0]
        pol.set_mask(("force",))
        b = pol.fuse(_Z_img(pol, frames), o_force, o_pose)[0]
        c = pol.fuse(_Z_img(pol, frames), o_force * 0, o_pose)[0]
    assert (a - b).abs().max() > 1e-5 and torch.allclose(b, c, atol=1e-6)


def test_patch_grid_follows_input_size():
    assert sota.PRESETS["paper"].grid == (7, 7) and sota.PRESETS["paper"].N_patch == 49
    assert sota.PRESETS["quick"].grid == (5, 5)
    cfg = sota.PRESETS["quick"]
    pol = sota.Policy(cfg, "sota")
    with torch.no_grad():
        Z = pol.encode_frames(torch.rand(1, 3, cfg.image_size, cfg.image_size))
        assert Z.shape == (1, 25, cfg.d_model)
        assert pol.encode_frames(torch.rand(1, 3, 48, 48)).shape == (1, 9, cfg.d_model)
        pc = sota.Policy(cfg, "concat")
        assert pc.encode_frames(torch.rand(2, 3, 80, 80)).shape == (2, 1, cfg.d_vis)


def test_pe_2d_is_deterministic_and_distinct():
    pe = sota.sincos_2d(7, 7, 64)
    assert pe.shape == (49, 64) and torch.equal(pe, sota.sincos_2d(7, 7, 64))
    d = torch.cdist(pe, pe) + torch.eye(49)
    assert d.min() > 1e-3                          # every patch gets its own code


# ----------------------------------------------------------------------------- diffusion
def test_schedule_matches_squared_cosine_closed_form():
    N, s = 100, 0.008
    sch = sota.DiffusionSchedule(N, s, 0.999)
    f = lambda t: math.cos((t / N + s) / (1 + s) * math.pi / 2) ** 2
    closed = torch.tensor([f(i + 1) / f(0) for i in range(N)], dtype=torch.float64)
    betas = torch.tensor([1 - f(i + 1) / f(i) for i in range(N)], dtype=torch.float64)
    unclipped = betas < 0.999
    assert unclipped[:-1].all() and not unclipped[-1]   # only the last beta hits the cap
    assert torch.allclose(sch.betas, betas.clamp(max=0.999), atol=1e-12)
    assert torch.allclose(sch.alphas_cumprod[:-1], closed[:-1], rtol=1e-10, atol=1e-14)
    assert abs(sch.alphas_cumprod[-1] - closed[-2] * 0.001) < 1e-12
    assert (sch.alphas_cumprod.diff() < 0).all()


def test_ddim_with_oracle_noise_predictor_recovers_the_clean_sample():
    sch = sota.DiffusionSchedule(100)
    g = torch.Generator().manual_seed(0)
    # float64: at t = N_diff-1, alpha_bar is ~1e-7 and x0 = (y - sqrt(1-ab) eps)/sqrt(ab)
    # amplifies float32 rounding by 1/sqrt(ab) ~ 3e3 (2e-4 error in float32; no bug)
    x0 = torch.rand(3, 16, 10, generator=g, dtype=torch.float64) * 1.8 - 0.9   # inside the clip
    noise = torch.randn(3, 16, 10, generator=g, dtype=torch.float64)

    def oracle(y, s):          # the eps that maps y back to x0 at step s
        ab = sch.alphas_cumprod[s].view(-1, 1, 1)
        return (y - ab.sqrt() * x0) / (1 - ab).sqrt()

    for n_infer in (1, 2, 3, 7, 10, 100):
        out = sota.ddim_sample(oracle, noise, sch, n_infer)
        assert (out - x0).abs().max() < 1e-9, n_infer
    # a wrong predictor (zeros) does not recover x0: the test can fail
    assert (sota.ddim_sample(lambda y, s: torch.zeros_like(y), noise, sch, 10) - x0).abs().max() > 0.1
    ts = sch.ddim_timesteps(10)
    assert ts[0] == 99 and ts == sorted(ts, reverse=True) and len(set(ts)) == 10
    with pytest.raises(ValueError):
        sch.ddim_timesteps(0)
    with pytest.raises(ValueError):
        sch.ddim_timesteps(101)


def test_policy_sample_is_deterministic_given_noise_and_clipped():
    torch.manual_seed(0)
    pol = sota.Policy(TINY, "sota").eval()
    frames, o_force, o_pose, _ = _inputs(TINY)
    with torch.no_grad():
        Z_fused, _ = pol.fuse(_Z_img(pol, frames), o_force, o_pose)
    noise = torch.randn(2, TINY.T_h, TINY.d_action)
    a = pol.sample(Z_fused, 3, noise=noise)
    b = pol.sample(Z_fused, 3, noise=noise.clone())
    assert a.shape == (2, TINY.T_h, TINY.d_action) and torch.equal(a, b)
    assert a.abs().max() <= 1.0
    c = pol.sample(Z_fused, 1, generator=torch.Generator().manual_seed(1))
    d = pol.sample(Z_fused, 1, generator=torch.Generator().manual_seed(1))
    assert torch.equal(c, d)


def test_ema_decay_and_update():
    ema_decay = lambda k: min(0.9999, 1 - (1 + k) ** -0.75)
    lin = torch.nn.Linear(1, 1, bias=False)
    with torch.no_grad():
        lin.weight.fill_(2.0)
    ema = sota.EMA(lin)
    assert ema.decay(0) == 0.0 and abs(ema.decay(10) - ema_decay(10)) < 1e-15
    assert ema.decay(10 ** 9) == 0.9999
    expect, vals = 2.0, [5.0, -1.0, 3.0, 0.5]
    with torch.no_grad():
        lin.weight.fill_(7.0)                   # step 0: decay 0 copies the model
        ema.update(lin)
        expect = 7.0
        for k, v in enumerate(vals, start=1):
            lin.weight.fill_(v)
            ema.update(lin)
            expect = ema_decay(k) * expect + (1 - ema_decay(k)) * v
    assert abs(ema.model.weight.item() - expect) < 1e-6
    assert not ema.model.weight.requires_grad
    e2 = sota.EMA(lin)
    e2.load_state_dict(ema.state_dict())
    assert e2.step == ema.step == 5 and torch.equal(e2.model.weight, ema.model.weight)


# ----------------------------------------------------------------------------- explain
@pytest.mark.parametrize("fusion", ["sota", "ca"])
def test_modal_ratios_and_heatmap(fusion):
    torch.manual_seed(0)
    pol = sota.Policy(TINY, fusion)
    frames, o_force, o_pose, _ = _inputs(TINY)
    with torch.no_grad():
        Z_img = _Z_img(pol, frames)
        r = pol.modal_ratios(Z_img, o_force, o_pose)
        hm = pol.heatmap(Z_img, o_force, o_pose)
        # independent leave-one-out for the force token of sample 0, frame 1
        tokens, _ = pol._tokens(Z_img, o_force, o_pose)
        Zf = pol._frame(tokens)[0]
        diffs = []
        for m in range(3):
            t = tokens.clone()
            t[:, m] = 0
            diffs.append((Zf - pol._frame(t)[0]).norm(dim=-1))
        ref = diffs[0][1] / sum(d[1] for d in diffs)
    B, T = 2, TINY.T_w
    assert r.shape == (B, T, 3) and (r >= 0).all()
    assert torch.allclose(r.sum(-1), torch.ones(B, T), atol=1e-6)
    assert abs(r[0, 1, 0] - ref) < 1e-6
    h, w = TINY.grid
    assert hm.shape == (B, T, h, w) and (hm >= 0).all()
    # eq. (heatmap): the map carries w_sota of the frame as its total mass
    assert torch.allclose(hm.sum((-1, -2)), r[..., 2], atol=1e-6)


# ----------------------------------------------------------------------------- config
def test_config_round_trip_and_errors():
    for cfg in sota.PRESETS.values():
        d = dataclasses.asdict(cfg)
        assert sota.Config.from_dict(d) == cfg
    with pytest.raises(ValueError, match="unknown"):
        sota.Config.from_dict({"d_modle": 3})
    with pytest.raises(ValueError):
        sota.Config(N_infer=0)
    with pytest.raises(ValueError, match="T_h"):
        sota.Config(T_h=10)
    with pytest.raises(ValueError, match="unet_groups"):
        sota.Config(unet_dims=(60, 120, 240))
    # types and ranges, checked before any arithmetic (a str or a 0 once crashed deep inside)
    for bad, says in (({"d_model": "big"}, "d_model='big' must be an integer >= 1"),
                      ({"n_heads": 0}, "n_heads=0 must be an integer >= 1"),
                      ({"image_size": True}, "image_size=True must be an integer"),
                      ({"d_cond": -1}, "d_cond=-1 must be an integer >= 0"),
                      ({"ema_max": 1.5}, "ema_max=1.5 must be a number in [0, 1]"),
                      ({"channels_last": 1}, "channels_last=1 must be true or false"),
                      ({"unet_dims": [32, 0]}, "unet_dims=[32, 0] must be a non-empty list")):
        with pytest.raises(ValueError, match=re.escape(says)):
            sota.Config.from_dict(bad)
    with pytest.raises(ValueError):
        sota.Policy(TINY, "film")
    pc = sota.Policy(TINY, "concat")
    frames, o_force, o_pose, _ = _inputs(TINY)
    Z = _Z_img(pc, frames)
    for fn in (pc.modal_ratios, pc.heatmap):
        with pytest.raises(ValueError, match="sota or ca"):
            fn(Z, o_force, o_pose)


def test_paper_preset_parameter_counts_match_table_II():
    """Table II within 15% (built on the meta device: no memory, no init time)."""
    for fusion, (dp_m, fu_m, tot_m) in sota.TABLE_II_M.items():
        with torch.device("meta"):
            c = sota.param_counts(sota.Policy(sota.PRESETS["paper"], fusion))
        assert abs(c["dp"] / 1e6 - dp_m) <= 0.15 * dp_m, (fusion, c)
        assert abs(c["total"] / 1e6 - tot_m) <= 0.15 * tot_m, (fusion, c)
        if fu_m:
            assert abs(c["fusion"] / 1e6 - fu_m) <= 0.15 * fu_m, (fusion, c)
        else:
            assert c["fusion"] == 0


@pytest.mark.parametrize("fusion", sota.FUSIONS)
def test_bf16_autocast_forward_and_loss_are_finite(fusion):
    """The mixed-precision path of 03_train (autocast), here as CPU bf16: finite loss and
    gradients; SO-TA's Pi and zeta stay float32."""
    torch.manual_seed(0)
    pol = sota.Policy(TINY, fusion)
    frames, o_force, o_pose, actions = _inputs(TINY)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        Z_fused, aux = pol.fuse(_Z_img(pol, frames), o_force, o_pose)
        loss = pol.loss(Z_fused, actions, n_draws=2)
    loss.float().backward()
    assert torch.isfinite(loss)
    assert all(torch.isfinite(p.grad).all() for p in pol.parameters() if p.grad is not None)
    if fusion == "sota":
        assert aux["Pi"].dtype == torch.float32 and aux["zeta"].dtype == torch.float32
        assert torch.allclose(aux["Pi"].sum(-2), torch.full_like(aux["Pi"][..., 0, :], 1 / TINY.N_patch),
                              atol=1e-6)


# ----------------------------------------------------------------------------- standing alone
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# What a reader lifts into another project to use the model: sota.py and the part of lib/
# it imports (the feature layout; lib/__init__ comes with the package). No simulator.
STANDALONE = ("sota.py", "lib/__init__.py", "lib/layout.py")


def _fresh_python(code, cwd):
    """Run `code` in a new interpreter in `cwd` with nothing of the repository on its path
    but what `cwd` holds; its stdout."""
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env["OMP_NUM_THREADS"] = "1"
    r = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], cwd=cwd, env=env,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    return r.stdout


@pytest.mark.slow
def test_import_sota_loads_no_simulator_code():
    """`import sota` in a fresh process loads neither PyBullet nor a chapter (02_preprocess
    imports 01_collect, and so PyBullet), and of the repository only STANDALONE."""
    out = _fresh_python("""
        import os, sys
        import sota
        root = os.path.realpath(os.getcwd())
        # the installed packages, which a clean clone keeps inside the repository (.venv)
        env = os.path.realpath(sys.prefix)
        print([m for m in sys.modules if "pybullet" in m or m in ("01_collect", "02_preprocess")])
        paths = {os.path.realpath(f) for f in
                 (getattr(m, "__file__", None) for m in list(sys.modules.values()))
                 if f and os.path.isabs(f)}       # torch._ops and torch._classes have bare names
        files = {os.path.relpath(f, root) for f in paths
                 if not f.startswith(env + os.sep) and "site-packages" not in f}
        print(sorted(f for f in files if not f.startswith("..")))
    """, ROOT)
    loaded, files = out.strip().splitlines()
    assert loaded == "[]"
    assert set(eval(files)) <= set(STANDALONE), files


@pytest.mark.slow
def test_sota_runs_copied_alone(tmp_path):
    """sota.py and STANDALONE, copied into an empty folder, build a Policy and run a
    forward pass and a sampled chunk there, in a fresh process."""
    for f in STANDALONE:
        os.makedirs(tmp_path / os.path.dirname(f), exist_ok=True)
        shutil.copy(os.path.join(ROOT, f), tmp_path / f)
    out = _fresh_python("""
        import os, torch
        import sota
        assert os.path.dirname(os.path.abspath(sota.__file__)) == os.getcwd()
        torch.manual_seed(0)
        cfg = sota.Config(image_size=32, resnet_width=8, d_model=32, d_att=16, n_heads=2,
                          unet_dims=(16, 32, 64), d_step=16)
        pol = sota.Policy(cfg, "sota").eval()
        frames = torch.rand(2, cfg.T_w, 3, 32, 32)
        o_force, o_pose = torch.randn(2, cfg.T_w, cfg.d_force), torch.randn(2, cfg.T_w, cfg.d_pose)
        with torch.no_grad():
            Z_fused, aux = pol.encode_obs(frames, o_force, o_pose)
            a = pol.sample(Z_fused, 2, generator=torch.Generator().manual_seed(0))
        assert a.shape == (2, cfg.T_h, cfg.d_action) and torch.isfinite(a).all()
        assert aux["zeta"].shape == (2, cfg.T_w, cfg.N_patch)
        print("ok", cfg.T_w, cfg.d_force, cfg.d_pose, cfg.d_action)
    """, tmp_path)
    assert out.split() == ["ok", "8", "9", "10", "10"]

"""Does a frozen encoder's offset estimate fade as the hand descends?

The connector policy's failures stop correcting about 8 mm off in x while they descend
(docs/notebook/connector.md, 2026-12-23). If the frozen encoder's features say less
about the offset the lower the camera is (the expert is aligned by then, so the
pretraining saw few large offsets there), the policy would read "aligned" and stop. This
tool fits, on the training episodes' approach frames, the same read-out the recipe's
encoder was pretrained through (lib/vision_probe.py --height-head: a linear map of the
mean token z and of h z, h the standardised TCP height), by ridge in closed form, to the
demonstration-end labels (each frame's own future displacement, mm). On the validation
episodes it prints, per band of the TCP's height above where the demonstration ends:
the frames, the label's spread in x, the RMSE and mean error in x, and the slope of the
estimate on the label (1: the offset is read in full; near 0: it has faded).

Run (about 2 min on one core for the connector's 200 demonstrations):
    .venv/bin/python diagnostics/encoder_height.py --data data/connector/dataset.npz \
        --encoder runs/connector_encoder/encoder.pt
"""

import argparse
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from lib import import_stage                           # noqa: E402

BANDS_MM = (0.0, 10.0, 20.0, 40.0, 1e9)   # the TCP's height above the demonstration's end


def band_table(h_mm, y, pred, bands=BANDS_MM):
    """Per height band: dict(lo, hi, n, label_sd, rmse, bias, slope) of the x column of
    y (labels) and pred (estimates), both (n, 2) in mm."""
    rows = []
    for lo, hi in zip(bands[:-1], bands[1:]):
        m = (h_mm >= lo) & (h_mm < hi)
        if m.sum() < 3:
            continue
        yx, px = y[m, 0], pred[m, 0]
        var = yx.var()
        rows.append(dict(lo=lo, hi=hi, n=int(m.sum()), label_sd=float(yx.std()),
                         rmse=float(np.sqrt(((px - yx) ** 2).mean())), bias=float((px - yx).mean()),
                         slope=float(((yx - yx.mean()) * (px - px.mean())).mean() / var) if var > 0
                         else float("nan")))
    return rows


def mean_tokens(policy, frames, batch=64):
    """uint8 frames (n, H, W, 3) -> the encoder's mean patch token (n, d_model): what the
    recipe's pretraining head read (vision_probe --readout mean)."""
    import torch
    import sota
    with torch.no_grad():
        return np.concatenate([policy.encode_frames(sota.frames_to_tensor(frames[a:a + batch]))
                               .mean(1).float().numpy() for a in range(0, len(frames), batch)])


def fit_readout(policy, ds, train_eps, lam):
    """The height-affine read-out (W0 z + h W1 z + b, h the TCP's height above the
    demonstration's end, standardised), ridge-fitted on train_eps' approach frames to the
    demo-end labels (mm). -> dict: predict(Z, h_mm) -> (n, 2) mm; features(eps) -> (Z, h_mm,
    labels) of those episodes' approach frames; y_train, the training labels."""
    from lib import vision_probe as V
    ends = V.demo_end_positions(ds, np.arange(int(ds.episode.max()) + 1))
    end_z = {e: float(ds.tcp_pos[np.flatnonzero(ds.episode == e)[-1], 2]) for e in ends}

    def features(eps):
        i, y = V.probe_frames(ds, eps, ends, phases=(0,))
        h = np.array([1000.0 * (ds.tcp_pos[k, 2] - end_z[ds.episode[k]]) for k in i])
        return mean_tokens(policy, ds.frames[i]), h, y
    Z_tr, h_tr, y_tr = features(train_eps)
    mu, sd = h_tr.mean(), h_tr.std() + 1e-9
    X = lambda Z, h: np.c_[Z, ((h - mu) / sd)[:, None] * Z]     # the height-affine read-out
    f = V.ridge_fit(X(Z_tr, h_tr), y_tr, lam)
    return dict(predict=lambda Z, h: f(X(Z, np.asarray(h, float))), features=features,
                y_train=y_tr)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--data", required=True, help="dataset.npz of 02_preprocess")
    ap.add_argument("--encoder", required=True, help="encoder.pt of lib/vision_probe.py --save-encoder")
    ap.add_argument("--train-episodes", type=int, default=170, help="episodes to fit the read-out on")
    ap.add_argument("--lam", type=float, default=1.0,
                    help="ridge penalty (per frame, on standardised features)")
    args = ap.parse_args(argv)
    import torch
    torch.set_num_threads(1)
    import sota
    from lib import vision_probe as V
    from lib.run_files import TrainError, load_encoder
    pre = import_stage("02_preprocess")
    try:
        ds = pre.load_dataset(args.data)
    except pre.PreprocessError as e:
        raise SystemExit(f"error: --data: {e}")
    torch.manual_seed(0)
    policy = sota.Policy(sota.PRESETS["quick"], fusion="sota")
    try:
        load_encoder(policy, args.encoder)
    except TrainError as e:
        raise SystemExit(f"error: {e}")
    policy.eval()
    train_eps, val_eps = V.split_episodes(ds, args.train_episodes)
    fit = fit_readout(policy, ds, train_eps, args.lam)
    Z_va, h_va, y_va = fit["features"](val_eps)
    y_tr = fit["y_train"]
    pred = fit["predict"](Z_va, h_va)
    r2 = V.r2(y_va, pred)
    print(f"{args.encoder}: {len(y_tr)} training / {len(y_va)} validation approach frames; "
          f"R2 x {r2[0]:.3f} y {r2[1]:.3f}")
    print("height above the end (mm)   frames   label sd x   RMSE x   mean error x   slope")
    for r in band_table(h_va, y_va, pred):
        hi = "up" if r["hi"] > 1e8 else f"{r['hi']:.0f}"
        print(f"  {r['lo']:4.0f}-{hi:<4}                 {r['n']:6d}   {r['label_sd']:8.2f}   "
              f"{r['rmse']:6.2f}   {r['bias']:+12.2f}   {r['slope']:5.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

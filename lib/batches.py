"""03_train's batches: the distinct frames of a batch, the gathers into them, the shifts.

    Batch                               one batch: U distinct frames (or their tokens),
                                        the (B, T_w) gather into them, the normalised
                                        force, pose and action windows; split for
                                        gradient accumulation
    BatchMaker                          the per-step arrays normalised once; a batch of
                                        pair ids -> Batch, augmented by random_shift
    random_shift, shift_frames          the image augmentation: an integer shift per
                                        distinct frame, edges replicated, one gather
    FeatureCache                        --feature-cache: a frozen encoder's tokens Z_img of
                                        every frame, computed once at a few shifts

Which windows a batch holds is 03_train's (RunSampler, keyframe_weights,
start_weights), and so is every seed (03_train.step_seed).
"""
import numpy as np
import torch

import sota
from lib import import_stage


class Batch:
    """One batch: the distinct frames and gathers into them.

    img (U, 3, H, W) float in [0, 1], channels_last (with a FeatureCache: the frames'
    tokens Z_img (U, N_patch, d_model) instead); inv (B, T_w) long: row of img for
    each window frame; force (B, T_w, 9), pose (B, T_w, 10), actions (B, T_h, 10),
    all normalised to [-1, 1] by the training normaliser.
    """

    def __init__(self, img, inv, force, pose, actions):
        self.img, self.inv, self.force, self.pose, self.actions = img, inv, force, pose, actions

    def to(self, device, non_blocking=False):
        return Batch(*(t.to(device, non_blocking=non_blocking) for t in
                       (self.img, self.inv, self.force, self.pose, self.actions)))

    def split(self, size):
        """Chunks of `size` windows (for gradient accumulation); frames are re-gathered."""
        B = self.inv.shape[0]
        for a in range(0, B, size):
            inv = self.inv[a:a + size]
            uniq, sub_inv = torch.unique(inv, return_inverse=True)
            yield Batch(self.img[uniq], sub_inv, self.force[a:a + size],
                        self.pose[a:a + size], self.actions[a:a + size])

    def __len__(self):
        return self.inv.shape[0]


def random_shift(frames, max_px, rng):
    """Shift each frame by an integer (dy, dx) in [-max_px, max_px], replicating the edge.

    frames (U, H, W, 3) uint8 torch. This equals 'pad max_px with edge replication,
    then a random crop of H x W' (Diffusion Policy / DrQ-style), done as one gather.
    """
    return shift_frames(frames, rng.integers(-max_px, max_px + 1, size=(frames.shape[0], 2)))


def shift_frames(frames, d):
    """frames (U, H, W, 3) shifted by the integer rows (dy, dx) of d (U, 2), edges replicated."""
    U, H, W, _ = frames.shape
    d = torch.as_tensor(d, dtype=torch.int64)
    rows = (torch.arange(H)[None, :] + d[:, :1]).clamp_(0, H - 1)     # (U, H)
    cols = (torch.arange(W)[None, :] + d[:, 1:]).clamp_(0, W - 1)     # (U, W)
    u = torch.arange(U)[:, None, None]
    return frames[u, rows[:, :, None], cols[:, None, :]]              # (U, H, W, 3)


class BatchMaker:
    """Holds the per-step arrays (normalised once) and builds Batch objects."""

    def __init__(self, ds, normalizer, in_ram=False):
        # Memory-mapped frames were as fast as a copy in RAM at 80 px (135 against 126
        # samples/s, the page cache holds them) and keep 130 MB less resident.
        frames = ds.frames
        if in_ram:
            frames = np.array(frames, copy=True)           # one sequential read
        self.frames, self.frames_in_ram = frames, frames is not ds.frames
        f32 = lambda x: np.ascontiguousarray(x, dtype=np.float32)
        self.force = f32(normalizer.normalize("force", np.asarray(ds.force)))
        self.pose = f32(normalizer.normalize("pose", np.asarray(ds.pose)))
        self.action = f32(normalizer.normalize("action", np.asarray(ds.action)))
        self.obs_idx = np.asarray(ds.obs_idx, dtype=np.int64)
        self.act_idx = np.asarray(ds.act_idx, dtype=np.int64)
        self.cache = None            # a FeatureCache: batches then carry tokens, not images

    def make(self, pairs, shift_px=0, rng=None):
        obs = self.obs_idx[pairs]                                  # (B, T_w) step ids
        act = self.act_idx[pairs]                                  # (B, T_h)
        uniq, inv = np.unique(obs, return_inverse=True)
        if self.cache is not None:   # Z_img (U, N_patch, d_model): one cached shift each
            img = self.cache.tokens_of(uniq, shift_px > 0, rng)
        else:
            frames = torch.from_numpy(np.asarray(self.frames[uniq]))   # (U, H, W, 3) uint8
            if shift_px > 0:
                frames = random_shift(frames, shift_px, rng)
            img = sota.frames_to_tensor(frames)                    # (U, 3, H, W), channels_last
        return Batch(img, torch.from_numpy(inv.reshape(obs.shape)),
                     torch.from_numpy(self.force[obs]), torch.from_numpy(self.pose[obs]),
                     torch.from_numpy(self.action[act]))


class FeatureCache:
    """The frozen encoder's tokens Z_img of every frame, computed once before training.

    With --freeze-encoder nothing in `Policy.encode_frames` learns (the ResNet, the patch
    projection and the fixed 2D PE), so a frame's tokens are the same at every step: the
    ResNet forward, most of a frozen-encoder step, can be paid once per frame instead of
    once per step. The image augmentation is kept in a cheaper form: each frame is
    encoded at `n_variants` shifts, variant 0 unshifted and the others at a random
    integer shift in [-shift_px, shift_px] fixed per (frame, variant); a training batch
    takes one variant per distinct frame at random, validation the unshifted one. So
    the augmentation draws from n_variants shifts per frame instead of (2 shift_px + 1)^2.
    Memory: n_variants x frames x N_patch x d_model float32 (374 MB a variant for the
    peg's 29k frames at the quick preset).
    """

    def __init__(self, policy, frames, n_variants, shift_px, seed, chunk=256, progress=True):
        n, K = len(frames), int(n_variants)
        step_seed = import_stage("03_train").step_seed  # the run's seeding
        shifts = np.zeros((K, n, 2), np.int64)         # variant 0: no shift
        for k in range(1, K):
            rng = np.random.default_rng(step_seed(seed, 0, k, 3))
            shifts[k] = rng.integers(-shift_px, shift_px + 1, size=(n, 2))
        self.tokens = None
        bar = None
        if progress:
            from tqdm import tqdm
            bar = tqdm(total=K * n, desc="cache Z_img", unit="frame", dynamic_ncols=True,
                       mininterval=1.0)
        was_training = policy.training
        policy.eval()
        with torch.no_grad():
            for a in range(0, n, chunk):
                raw = torch.from_numpy(np.array(frames[a:a + chunk]))     # (c, H, W, 3) copy
                for k in range(K):
                    x = shift_frames(raw, shifts[k, a:a + len(raw)]) if k else raw
                    Z = policy.encode_frames(sota.frames_to_tensor(x)).float()
                    if self.tokens is None:
                        self.tokens = torch.empty((K, n) + tuple(Z.shape[1:]))
                    self.tokens[k, a:a + len(raw)] = Z
                    if bar is not None:
                        bar.update(len(raw))
        policy.train(was_training)
        if bar is not None:
            bar.close()
        self.n_variants = K

    def tokens_of(self, frame_ids, augment, rng):
        """(U, N_patch, d_model) tokens of these frames: a random variant each when
        augmenting (training), the unshifted one otherwise (validation)."""
        k = (rng.integers(0, self.n_variants, size=len(frame_ids)) if augment and self.n_variants > 1
             else np.zeros(len(frame_ids), np.int64))
        return self.tokens[torch.from_numpy(k), torch.from_numpy(np.asarray(frame_ids))]

    @property
    def megabytes(self):
        return self.tokens.numel() * self.tokens.element_size() / 2 ** 20

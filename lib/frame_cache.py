"""04_rollout's frame cache: each distinct camera frame through the image encoder once.

    FrameCache                          the patch tokens of the frames a window holds, keyed
                                        by the frame's bytes (PolicyRunner's cache)
    encode_new_frames                   the frames several episodes' windows lack, encoded
                                        together in batches (rollout_batch's decision round)

A window of T_w = 8 frames gains one frame per control step, so with the cache each frame
is encoded once, not once in each of the T_w windows that hold it (Table III's "with
cache": a batch-1 decision encodes only the newest frame; lib/latency.py times both).
"""
import collections
import hashlib

import numpy as np
import torch

import sota


class FrameCache:
    """Patch tokens of each distinct frame, encoded once. Keyed by the frame's bytes, so
    it needs no knowledge of how ObsWindow pads the window: the T_w-1 older frames of a
    window were all seen at earlier steps, and padding repeats a frame already cached."""

    def __init__(self, policy, capacity):
        self.policy = policy
        self.capacity = capacity
        self.tokens = collections.OrderedDict()
        self.n_encoded = 0

    @staticmethod
    def key(frame):
        return hashlib.blake2b(np.ascontiguousarray(frame).tobytes(), digest_size=16).digest()

    def lacking(self, frames):
        """[(key, frame)] of the distinct frames not cached yet, in first-seen order."""
        out = {}
        for f in frames:
            k = self.key(f)
            if k not in self.tokens and k not in out:
                out[k] = f
        return list(out.items())

    def put(self, key, tokens):
        """Store one frame's tokens (N_patch, d_model), encoded by the caller."""
        self.tokens[key] = tokens
        self.n_encoded += 1

    def get(self, frames):
        """(T_w,H,W,3) uint8 -> (T_w, N_patch, d_model), encoding only unseen frames."""
        keys = [self.key(f) for f in frames]
        missing = [i for i, k in enumerate(keys) if k not in self.tokens]
        uniq = list(dict.fromkeys(keys[i] for i in missing))
        if uniq:
            first = {k: i for i, k in reversed(list(enumerate(keys)))}
            batch = np.stack([frames[first[k]] for k in uniq])
            with torch.no_grad():
                z = self.policy.encode_frames(sota.frames_to_tensor(batch))
            self.n_encoded += len(uniq)
            for k, zk in zip(uniq, z):
                self.tokens[k] = zk
        for k in keys:
            self.tokens.move_to_end(k)
        while len(self.tokens) > self.capacity:
            self.tokens.popitem(last=False)
        return torch.stack([self.tokens[k] for k in keys])


# Frames per encoder call in encode_new_frames (16 envs x n_action = 4 new frames are 64
# per decision round): measured on the 2-core EPYC at 80 px, one thread, the ResNet
# costs 4.0 ms a frame at batch 1, 2.2 ms at 8-32 and 2.4 ms at 64.
ENCODE_BATCH_MAX = 32


def encode_new_frames(runners):
    """Encode the frames that the runners' windows hold and their caches lack, all runners
    together, in batches of at most ENCODE_BATCH_MAX; each frame's tokens go to its own
    runner's cache. With encode_on_push these are none (push encoded them)."""
    todo = [(r, k, f) for r in runners if r.use_cache for k, f in r.cache.lacking(r.window.frames())]
    if not todo:
        return
    policy = runners[0].policy
    with torch.no_grad():
        for i in range(0, len(todo), ENCODE_BATCH_MAX):
            part = todo[i:i + ENCODE_BATCH_MAX]
            z = policy.encode_frames(sota.frames_to_tensor(np.stack([f for _, _, f in part])))
            for (r, k, _), zk in zip(part, z):
                r.cache.put(k, zk)

"""Videos of the chapters, beside them: rollouts (04_rollout --video) and the explain
overlay (05_explain), written with opencv.

Formats, in order of preference: VP9 in WebM plays in every current browser (and so in a
README or a notebook); mp4v (MPEG-4 Part 2) in MP4 plays in desktop players only. The
pinned opencv-python-headless wheel bundles an FFmpeg that writes VP9; `video_format`
probes once per process and falls back to mp4v with a note. Every file is written under
a temporary name in the same folder and renamed when complete.
"""
import contextlib
import os
import sys
import tempfile

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from lib import import_stage                                   # noqa: E402

VIDEO_FORMATS = (("VP90", ".webm"), ("mp4v", ".mp4"))   # (fourcc, file extension)
VIDEO_PANEL_PX = 240            # each panel of the explain video is upscaled to this size
_VIDEO_FORMAT = []              # the probed choice, once per process


class VideoError(Exception):
    """opencv cannot write a video here (no usable codec, or the file will not open)."""


@contextlib.contextmanager
def _quiet_stderr():
    """Silence file descriptor 2 while a cv2.VideoWriter opens. FFmpeg prints "tag
    'VP90' is not supported with codec id ... format 'webm'" for every WebM file (Matroska
    names its codecs, it has no fourcc table) and then writes VP9 all the same; whether
    the writer opened is checked with isOpened() instead."""
    sys.stderr.flush()
    saved, null = os.dup(2), os.open(os.devnull, os.O_WRONLY)
    os.dup2(null, 2)
    try:
        yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)
        os.close(null)


def _writer(path, fourcc, fps, width, height):
    import cv2
    with _quiet_stderr():
        return cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*fourcc), float(fps),
                               (int(width), int(height)))


def video_format():
    """(fourcc, extension) of the first VIDEO_FORMATS entry this opencv can write, found
    by writing two 32x32 frames into a temporary folder. Falls back to mp4v with a note
    on stderr (once per process) when VP9 WebM cannot be written."""
    if not _VIDEO_FORMAT:
        import cv2
        for fourcc, ext in VIDEO_FORMATS:
            with tempfile.TemporaryDirectory() as d:
                probe = os.path.join(d, "probe" + ext)
                vw = _writer(probe, fourcc, 10.0, 32, 32)
                ok = vw.isOpened()
                for _ in range(2 if ok else 0):
                    vw.write(np.zeros((32, 32, 3), np.uint8))
                vw.release()
                ok = ok and os.path.exists(probe) and os.path.getsize(probe) > 0
            if ok:
                _VIDEO_FORMAT.append((fourcc, ext))
                break
        else:
            raise VideoError(f"cv2.VideoWriter can write none of {VIDEO_FORMATS}")
        if _VIDEO_FORMAT[0] != VIDEO_FORMATS[0]:
            print(f"note: this opencv ({cv2.__version__}) cannot write {VIDEO_FORMATS[0][0]} "
                  f"{VIDEO_FORMATS[0][1]} (browser-playable); writing {fourcc} {ext}, which "
                  f"browsers do not play", file=sys.stderr)
    return _VIDEO_FORMAT[0]


def write_frames(path, frames, fps):
    """BGR uint8 frames (an iterable of (H, W, 3), all the same size) -> a video at fps.
    The extension of `path` is replaced by video_format()'s; the container follows the
    extension, so the temporary name is NAME.tmp.EXT. Returns the path written."""
    fourcc, ext = video_format()
    final = os.path.splitext(path)[0] + ext
    tmp = os.path.splitext(path)[0] + ".tmp" + ext
    vw = None
    try:
        for frame in frames:
            if vw is None:
                vw = _writer(tmp, fourcc, fps, frame.shape[1], frame.shape[0])
                if not vw.isOpened():
                    raise VideoError(f"{final}: cv2.VideoWriter ({fourcc}) could not open")
            vw.write(frame)
    finally:
        if vw is not None:
            vw.release()
    if vw is None:
        raise VideoError(f"{path}: no frames to write")
    os.replace(tmp, final)
    return final


# ----------------------------------------------------------------------------- 04_rollout
def write_rollout_video(frames, path, fps=None):
    """04_rollout's recording: per control step (wrist rgb, third-person rgb), the wrist
    view scaled to the third-person height beside it. fps defaults to CONTROL_HZ."""
    import cv2
    fps = fps or import_stage("01_collect").CONTROL_HZ

    def rows():
        for wrist, third in frames:
            h = third.shape[0]
            w = cv2.resize(wrist, (h, h), interpolation=cv2.INTER_NEAREST)
            yield cv2.cvtColor(np.concatenate([w, third], axis=1), cv2.COLOR_RGB2BGR)
    return write_frames(path, rows(), fps)


# ----------------------------------------------------------------------------- 05_explain
def _explain_modules():
    from lib import report
    return import_stage("05_explain"), report


def _bar_panel(ratios_k, size_px):
    """A size_px x size_px BGR panel with the three ratios as horizontal bars."""
    import cv2
    ex, report = _explain_modules()
    panel = np.full((size_px, size_px, 3), 255, np.uint8)
    h = size_px // (len(ex.MODALITIES) + 1)
    for i, (m, v) in enumerate(zip(ex.MODALITIES, ratios_k)):
        y = h // 2 + i * h + h // 3
        rgb = tuple(int(report.MODALITY_COLOURS[m][j:j + 2], 16) for j in (1, 3, 5))
        x1 = 70 + int((size_px - 80) * float(v))
        cv2.rectangle(panel, (70, y), (x1, y + h // 2), rgb[::-1], -1)
        cv2.putText(panel, m, (4, y + h // 2 - 2), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1)
        cv2.putText(panel, f"{100 * v:.1f}%", (74, y - 3), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
    return panel


def video_frames(expl, size_px=VIDEO_PANEL_PX, mode="nearest"):
    """Yields BGR frames: RGB | heatmap overlay (not for concat) | ratio bars, with the
    time and phase written on the first panel."""
    import cv2
    ex, report = _explain_modules()
    vmin, vmax = report.heat_range(expl.heat) if expl.heat is not None else (0.0, 1.0)
    for k in range(len(expl.frames)):
        rgb = expl.frames[k]
        panels = [rgb]
        if expl.heat is not None:
            panels.append(report.overlay_heatmap(rgb, expl.heat[k], vmax, mode=mode, vmin=vmin))
        panels = [cv2.resize(pn, (size_px, size_px), interpolation=cv2.INTER_NEAREST)[..., ::-1]
                  for pn in panels]
        panels.append(_bar_panel(expl.ratios[k], size_px))
        frame = np.ascontiguousarray(np.concatenate(panels, axis=1))
        label = f"t={expl.t_s[k]:.1f}s {ex.phase_name(expl.phase[k], expl.task)}"
        (tw, th), _ = cv2.getTextSize(label, cv2.FONT_HERSHEY_SIMPLEX, 0.45, 1)
        cv2.rectangle(frame, (0, 0), (tw + 8, th + 10), (0, 0, 0), -1)   # dark box: readable on any image
        cv2.putText(frame, label, (4, th + 5), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1)
        yield frame


def write_overlay_video(path, expl, fps=None, size_px=VIDEO_PANEL_PX, mode="nearest"):
    """05_explain's overlay.webm: the frames of video_frames at fps (default CONTROL_HZ).
    Returns the path written."""
    fps = fps or import_stage("01_collect").CONTROL_HZ
    return write_frames(path, video_frames(expl, size_px, mode), fps)

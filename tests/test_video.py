"""``python -m train.video``: a side-by-side GIF of two policies from the same initial condition."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from train import video


def _frames(path) -> list[np.ndarray]:
    im = Image.open(path)
    out = []
    for k in range(im.n_frames):
        im.seek(k)
        out.append(np.asarray(im.convert("RGB")))
    return out


def test_video_writes_a_real_time_side_by_side_gif(tmp_path, capsys):
    out = tmp_path / "v.gif"
    assert video.main(["--seconds", "0.2", "--size", "128", "--out", str(out), "--seed", "3"]) == out
    frames = _frames(out)
    assert len(frames) == 6  # t = 0 and every 4 steps (25 fps at dt = 0.01 s) up to 0.2 s
    assert Image.open(out).info["duration"] == 40  # ms per frame: real time
    assert frames[0].shape == (128, 256, 3)
    left, right = frames[0][:, :128], frames[0][:, 128:]
    body = slice(int(0.14 * 128), None)  # below the captions, which differ
    np.testing.assert_array_equal(left[body], right[body])  # the same initial condition in both panels
    assert not np.array_equal(frames[-1][body, :128], frames[-1][body, 128:])  # then the policies differ
    assert not np.array_equal(frames[0], frames[-1])
    assert "6 frames" in capsys.readouterr().out


def test_video_refuses_to_overwrite_and_bad_arguments(tmp_path):
    out = tmp_path / "v.gif"
    out.write_bytes(b"mine")
    with pytest.raises(FileExistsError, match="already exists"):
        video.main(["--seconds", "0.04", "--out", str(out)])
    assert out.read_bytes() == b"mine"
    with pytest.raises(ValueError, match="--out must end in .gif"):
        video.main(["--out", str(tmp_path / "v.mp4")])
    with pytest.raises(ValueError, match="--seconds must be positive, got 0.0"):
        video.main(["--seconds", "0", "--out", str(tmp_path / "w.gif")])
    with pytest.raises(ValueError, match="is not a run folder"):
        video.main(["--policy", str(tmp_path), "--out", str(tmp_path / "w.gif")])
    assert not (tmp_path / "w.gif").exists()

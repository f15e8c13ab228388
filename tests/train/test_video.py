"""``unicycle eval --video K``: episode K of each run filmed as the envs' rgb_array render mode
draws it, an MP4 with moviepy or else a GIF, its path printed; a bad K is one line."""

from __future__ import annotations

import pytest

from tests.helpers import run_unicycle
from unicycle_env.train import evaluate, video

pytestmark = pytest.mark.e2e  # eval runs that film an episode

SHORT = ["eval", "--episodes", "3", "--batch", "2", "--max-steps", "30", "--quiet"]


def _magic(path) -> str:
    head = path.read_bytes()[:12]
    if head[4:8] == b"ftyp":
        return "mp4"
    if head[:6] in (b"GIF87a", b"GIF89a"):
        return "gif"
    return repr(head)


def test_video_writes_a_valid_file_named_after_the_run(tmp_path, capsys):
    pytest.importorskip("moviepy")
    capsys.readouterr()
    code = evaluate.main([*SHORT[1:], "--shield", "both", "--video", "2", "--out",
                          str(tmp_path)])
    out = capsys.readouterr().out
    assert code == 0
    for shield in ("avoidance", "none"):
        path = tmp_path / f"video_paper-example1_{shield}_episode2.mp4"
        assert path.is_file() and path.stat().st_size > 1000, sorted(tmp_path.iterdir())
        assert _magic(path) == "mp4"
        assert f"video: {path}" in out
    assert not list(tmp_path.glob(".*tmp*"))  # written atomically, nothing left over


def test_without_moviepy_the_video_is_a_gif_of_every_other_period(tmp_path, capsys,
                                                                   monkeypatch):
    monkeypatch.setattr(video, "video_format", lambda: "gif")
    code, err = run_unicycle([*SHORT, "--shield", "off", "--video", "0", "--out", tmp_path],
                             capsys)
    assert code == 0, err
    path = tmp_path / "video_paper-example1_none_episode0.gif"
    assert _magic(path) == "gif"
    from PIL import Image

    with Image.open(path) as gif:
        # real time at 25 frames/s with 50 Hz control: a frame every 2 periods, and the start
        assert gif.n_frames == 30 // 2 + 1
        assert gif.size == (480, 480)


def test_a_finished_run_started_again_with_video_films_the_same_episodes(tmp_path, capsys,
                                                                          monkeypatch):
    """--video is not an option of the run's outputs: the run's folder is reused and the
    batch of episode K played again (the same episode as its rows)."""
    monkeypatch.setattr(video, "video_format", lambda: "gif")
    code, err = run_unicycle([*SHORT, "--shield", "on", "--out", tmp_path], capsys)
    assert code == 0, err
    before = (tmp_path / "episodes.csv").read_text()
    code, err = run_unicycle([*SHORT, "--shield", "on", "--video", "1", "--out", tmp_path],
                             capsys)
    assert code == 0, err
    assert (tmp_path / "episodes.csv").read_text() == before
    assert _magic(tmp_path / "video_paper-example1_avoidance_episode1.gif") == "gif"


@pytest.mark.parametrize("k", ["3", "-1", "x"])
def test_a_bad_episode_number_is_one_line_before_any_work(tmp_path, capsys, k):
    code, err = run_unicycle([*SHORT, "--video", k, "--out", tmp_path / "o"], capsys)
    assert code == 2 and len(err.splitlines()) == 1 and "--video" in err, err
    if k != "x":
        assert "from 0 to 2" in err, err
    assert not (tmp_path / "o").exists()


def test_the_help_text_says_what_video_takes():
    text = " ".join(evaluate.build_parser().format_help().split())
    assert "--video K" in text and "episode number" in text and "frames per second" in text
    assert "0 to --episodes minus 1" in text and ".mp4" in text and ".gif" in text


def test_frames_real_time_then_sped_up():
    assert video.frame_stride(30, 0.02) == 2  # 25 frames/s at 50 Hz
    assert video.frame_stride(30_000, 0.02) == 100  # 600 s in at most 300 frames
    assert video.frame_stride(10, 0.05) == 1

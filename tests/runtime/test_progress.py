"""Progress displays: a batch fit's faces per second, failures and end; the fit's and the track's line."""

import io
import logging

from fv_runtime.progress import BatchProgress, FitProgress, TrackProgress


class _Tty(io.StringIO):
    def isatty(self):
        return True


def test_batch_progress_on_a_terminal_counts_faces_and_failures():
    stream = _Tty()
    p = BatchProgress(3, stream=stream)
    p.update(2)
    p.update(0, failed=True)
    p.update(1)
    p.close()
    text = stream.getvalue()
    assert text.count("\r") == 3 and text.endswith("\n")
    last = text.rsplit("\r", 1)[1]
    assert "3/3" in last and "faces/s" in last and "1 failed" in last and "#" * BatchProgress.WIDTH in last
    assert p.faces == 3 and p.failed == 1 and p.rate() > 0


def test_batch_progress_elsewhere_logs_the_end(caplog):
    stream = io.StringIO()
    p = BatchProgress(2, stream=stream, every_s=3600)
    with caplog.at_level(logging.INFO, logger="fv_runtime.progress"):
        p.update(1)
        p.update(1)
    p.close()
    assert stream.getvalue() == ""
    [line] = [r.getMessage() for r in caplog.records]
    assert line.startswith("fit: 2/2") and "faces/s" in line and "failed" not in line
    quiet = BatchProgress(1, stream=_Tty(), enabled=False)
    quiet.update(1)
    assert quiet.stream.getvalue() == "" and quiet.faces == 1


def test_fit_and_track_progress_redraw_one_line_on_a_terminal_and_end_it(monkeypatch):
    clock = iter(range(100, 200))
    monkeypatch.setattr("fv_runtime.progress.time.monotonic", lambda: float(next(clock)))
    stream = _Tty()
    fit = FitProgress("face.jpg", stream=stream)
    for i in (1, 2):
        fit("fit_photo", i, 2, 0.5 / i)
    fit.close()
    fit.close()  # a second close adds nothing
    lines = stream.getvalue()
    assert lines.count("\r") == 2 and lines.endswith("\n") and lines.count("\n") == 1
    assert "face.jpg  fit_photo" in lines and "2/2" in lines and "#" * FitProgress.WIDTH in lines
    stream = _Tty()
    track = TrackProgress("clip.mp4", stream=stream)
    track("track", 10, 14.2)
    track.close()
    assert stream.getvalue().startswith("\rclip.mp4  track") and "14.2 frames/s" in stream.getvalue()
    assert stream.getvalue().endswith("\n")
    quiet = FitProgress("x", stream=_Tty(), enabled=False)
    quiet("fit_photo", 1, 1, 0.1)
    quiet.close()
    assert quiet.stream.getvalue() == ""

"""Progress of a batch fit: faces per second, failures, the end."""

import io
import logging

from fv_runtime.progress import BatchProgress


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

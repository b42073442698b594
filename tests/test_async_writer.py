"""BackgroundWriter: frame order, copies, bounded queue, error propagation, draining, crash safety."""

import json
import subprocess
import sys
import textwrap
import threading
import time

import numpy as np
import pytest

from warp_asph.async_writer import BackgroundWriter
from warp_asph.usd import FrameWriter, make_writer


class Recorder(FrameWriter):
    """Inner writer that records what it is given, optionally slowly or failing."""

    def __init__(self, delay=0.0, fail_at=None, gate=None):
        self.frames, self.events = [], []
        self.delay, self.fail_at, self.gate = delay, fail_at, gate
        self.threads = set()
        self.closed = False

    def write_frame(self, frame, time_, particles):
        self.threads.add(threading.get_ident())
        if self.gate is not None:
            self.gate.wait()
        if self.delay:
            time.sleep(self.delay)
        if frame == self.fail_at:
            raise OSError(28, f"No space left on device (frame {frame})")
        self.frames.append((frame, time_, particles))
        self.events.append(("write", frame))

    def close(self):
        self.closed = True
        self.events.append(("close", None))


def frame(n, k):
    return {"position": np.full((n, 3), k, np.float32), "radius": np.full(n, 0.01 * (k + 1), np.float32)}


def test_order_copies_and_worker_thread():
    inner = Recorder(delay=0.01)
    w = BackgroundWriter(inner, max_queued=2)
    buf = frame(4, 0)
    for k in range(8):
        buf["position"][:] = k  # the caller reuses one buffer for every frame
        buf["radius"][:] = 0.01 * (k + 1)
        w.write_frame(k, k * 0.1, buf)
    w.close()
    assert [f for f, _, _ in inner.frames] == list(range(8))
    assert [t for _, t, _ in inner.frames] == pytest.approx([k * 0.1 for k in range(8)])
    for k, (_, _, p) in enumerate(inner.frames):
        assert np.all(p["position"] == k)  # copied at hand-over, not aliased
        np.testing.assert_allclose(p["radius"], 0.01 * (k + 1))
    assert inner.threads and threading.get_ident() not in inner.threads
    assert w.frames_written == 8
    assert inner.events[-1] == ("close", None)


def test_queue_is_bounded_and_caller_does_not_wait_on_the_disk():
    gate = threading.Event()  # a disk that does not answer until the gate opens
    inner = Recorder(gate=gate)
    w = BackgroundWriter(inner, max_queued=2)
    t0 = time.perf_counter()
    for k in range(3):  # one in progress + two queued: none of these waits
        w.write_frame(k, 0.0, frame(2, k))
    assert time.perf_counter() - t0 < 0.5
    done = threading.Event()
    th = threading.Thread(target=lambda: (w.write_frame(3, 0.0, frame(2, 3)), done.set()))
    th.start()
    assert not done.wait(0.3)  # the fourth frame waits for a free slot
    assert inner.frames == []
    gate.set()
    assert done.wait(5.0)
    th.join()
    w.close()
    assert [f for f, _, _ in inner.frames] == [0, 1, 2, 3]


def test_worker_error_reaches_the_caller_at_next_write():
    inner = Recorder(fail_at=2)
    w = BackgroundWriter(inner, max_queued=2)
    for k in range(3):
        w.write_frame(k, 0.0, frame(2, k))
    with pytest.raises(OSError, match="No space left on device \\(frame 2\\)"):
        for k in range(3, 50):  # raised at the first write_frame after the failure is seen
            w.write_frame(k, 0.0, frame(2, k))
            time.sleep(0.01)
    w.close()  # reported once; close still closes the inner writer
    assert inner.closed
    assert [f for f, _, _ in inner.frames] == [0, 1]  # nothing after the failed frame


def test_worker_error_on_last_frame_reaches_close():
    inner = Recorder(fail_at=4, delay=0.01)
    w = BackgroundWriter(inner)
    for k in range(5):
        w.write_frame(k, 0.0, frame(2, k))
    with pytest.raises(OSError, match="frame 4"):
        w.close()
    assert inner.closed
    with pytest.raises(RuntimeError, match="closed"):
        w.write_frame(5, 0.0, frame(2, 5))


def test_close_drains_the_queue():
    inner = Recorder(delay=0.05)
    w = BackgroundWriter(inner, max_queued=3)
    for k in range(6):
        w.write_frame(k, 0.0, frame(3, k))
    assert w.frames_written < 6  # still writing when close is called
    w.close()
    assert inner.events == [("write", k) for k in range(6)] + [("close", None)]


def test_flush_waits_for_the_disk():
    inner = Recorder(delay=0.05)
    w = BackgroundWriter(inner)
    for k in range(3):
        w.write_frame(k, 0.0, frame(3, k))
    w.flush()
    assert w.frames_written == 3 and not inner.closed
    w.write_frame(3, 0.0, frame(3, 3))
    w.close()
    assert [f for f, _, _ in inner.frames] == [0, 1, 2, 3]


def test_bad_max_queued():
    with pytest.raises(ValueError, match="max_queued"):
        BackgroundWriter(Recorder(), max_queued=0)


@pytest.mark.parametrize("layout", ["single", "clips"])
def test_background_usd_roundtrip(tmp_path, layout):
    pytest.importorskip("pxr")
    from warp_asph.usd import read_usd_summary

    counts = [5, 9, 4]
    frames = [{**frame(n, k), "id": np.arange(n) + 10 * k} for k, n in enumerate(counts)]
    with make_writer(tmp_path / "fluid.usdc", layout=layout, background=True, fps=30,
                     dimension=3, schema="both") as w:
        assert isinstance(w, BackgroundWriter)
        for k, f in enumerate(frames):
            w.write_frame(k, k / 30, f)
    s = read_usd_summary(tmp_path / "fluid.usdc")
    assert s["counts"] == {float(k): n for k, n in enumerate(counts)}
    for k, f in enumerate(frames):
        np.testing.assert_array_equal(s["ids"][float(k)], f["id"])
        np.testing.assert_array_equal(s["radius"][float(k)], f["radius"])


CRASH = textwrap.dedent("""
    import json, os, sys, time
    import numpy as np
    sys.path.insert(0, {root!r})
    from warp_asph.usd import FrameWriter, make_writer

    class Slow(FrameWriter):  # a disk slower than the simulation
        def __init__(self, inner): self.inner = inner
        def write_frame(self, *a): time.sleep(0.05); self.inner.write_frame(*a)
        def close(self): self.inner.close()

    layout, out = sys.argv[1], sys.argv[2]
    from warp_asph.async_writer import BackgroundWriter
    w = BackgroundWriter(Slow(make_writer(out, layout=layout, fps=30, dimension=3)), max_queued=2)
    for k in range(8):
        n = 20 + k
        w.write_frame(k, k / 30, {{"position": np.full((n, 3), k, np.float32), "radius": np.full(n, 0.01, np.float32)}})
    done = w.frames_written
    print(json.dumps({{"handed": 8, "done": done}}), flush=True)
    os._exit(1)  # crash: no close, no flush, no atexit
""")


@pytest.mark.parametrize("layout", ["single", "clips"])
def test_crash_loses_at_most_the_queue_and_the_frame_in_progress(tmp_path, root, layout):
    pytest.importorskip("pxr")
    from warp_asph.usd import read_usd_summary

    script = tmp_path / "crash.py"
    script.write_text(CRASH.format(root=str(root)))
    out = tmp_path / "fluid.usdc"
    r = subprocess.run([sys.executable, str(script), layout, str(out)], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 1, r.stderr
    report = json.loads(r.stdout.strip().splitlines()[-1])
    s = read_usd_summary(out)  # the file left by the crash opens as a valid stage
    on_disk = len(s["frames"])
    assert s["frames"] == [float(k) for k in range(on_disk)]  # a prefix, in order
    assert report["done"] <= on_disk <= report["handed"]  # every completed frame is there
    assert on_disk >= report["handed"] - (2 + 1)  # lost: at most max_queued + the one in progress
    assert report["done"] < report["handed"]  # the crash really came with frames in flight
    for k in range(on_disk):
        assert s["counts"][float(k)] == 20 + k

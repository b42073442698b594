"""Frame output on a background thread, so the simulation does not wait on the disk.

:class:`BackgroundWriter` wraps any :class:`warp_asph.usd.FrameWriter`::

    writer = BackgroundWriter(UsdWriter("out/fluid.usdc", fps=50, dimension=2))
    writer.write_frame(k, t, particles)   # copies the arrays, queues them, returns
    writer.close()                        # writes what is queued, closes the inner writer

One worker thread calls the inner writer's ``write_frame`` in frame order.
The queue is bounded (``max_queued`` frames, default 2): when the disk is
slower than the simulation, ``write_frame`` blocks until a slot frees, so
memory stays bounded at ``max_queued`` + 1 frames of copies.

``write_frame`` copies every array it is given before it returns, so the
caller may reuse or overwrite its buffers at once.

Errors: an exception raised by the inner writer in the worker is re-raised
in the calling thread by the next ``write_frame`` or by ``close`` (the same
exception object, so its type and message survive); it is never dropped.
After an error the worker writes no further frames (the inner writer's
state is unknown), and later frames handed over are discarded.

Crash safety: every frame whose write the worker has completed is on disk
(the inner writers leave a valid file after every frame).  If the process
dies without ``close`` (killed, power loss), what is lost is at most the
frames still in the queue plus the one being written: ``max_queued`` + 1
frames.  An ordinary exception in the caller is not such a crash as long
as ``close`` runs (the runner calls it in ``finally``): ``close`` drains the
queue first.
"""

from __future__ import annotations

import queue
import threading

import numpy as np

from .usd import FrameWriter

__all__ = ["BackgroundWriter"]

_STOP = object()


def _copy_frame(particles: dict) -> dict:
    return {key: (None if value is None else np.array(value, copy=True))
            for key, value in particles.items()}


class BackgroundWriter(FrameWriter):
    """Runs ``inner.write_frame`` on one worker thread behind a bounded queue."""

    def __init__(self, inner: FrameWriter, *, max_queued: int = 2, on_written=None):
        if int(max_queued) < 1:
            raise ValueError(f"max_queued must be at least 1, got {max_queued!r}")
        self.inner = inner
        self.max_queued = int(max_queued)
        self._queue: queue.Queue = queue.Queue(maxsize=self.max_queued)
        self._error: BaseException | None = None
        self._error_reported = False
        self._closed = False
        self.frames_written = 0  # completed by the worker (read for progress / tests)
        #: called on the worker thread with the frame number once that frame is written
        #: (the runner writes the frame's metrics line then); may be set before the first frame
        self.on_written = on_written
        self._thread = threading.Thread(target=self._work, name="warp_asph-frame-writer", daemon=True)
        self._thread.start()

    # --------------------------------------------------------------- worker side
    def _work(self) -> None:
        while True:
            item = self._queue.get()
            try:
                if item is _STOP:
                    return
                if self._error is None:
                    frame, time, particles = item
                    self.inner.write_frame(frame, time, particles)
                    self.frames_written += 1
                    if self.on_written is not None:
                        self.on_written(frame)
            except BaseException as exc:  # noqa: BLE001 - handed to the caller's thread
                self._error = exc
            finally:
                self._queue.task_done()

    # --------------------------------------------------------------- caller side
    def _raise_pending(self) -> None:
        if self._error is not None and not self._error_reported:
            self._error_reported = True
            raise self._error

    def write_frame(self, frame: int, time: float, particles: dict) -> None:
        if self._closed:
            raise RuntimeError("BackgroundWriter is closed")
        self._raise_pending()
        self._queue.put((int(frame), float(time), _copy_frame(particles)))

    def flush(self) -> None:
        """Wait until every queued frame is written; raise a pending worker error."""
        self._queue.join()
        self._raise_pending()

    def close(self) -> None:
        """Write every queued frame, stop the worker, close the inner writer; raise a pending error."""
        if self._closed:
            return
        self._closed = True
        self._queue.put(_STOP)
        self._thread.join()
        try:
            self.inner.close()
        finally:
            self._raise_pending()

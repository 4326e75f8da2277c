"""Files written off the control loop: a background thread takes whole chunks, so a
250 Hz loop never waits on the disk (the link's .tlog, the flight's signal CSV)."""

from __future__ import annotations

import queue
import threading

class BackgroundFile:
    """A log file whose write system calls happen on a thread of its own, never in the loop.

    A ``write()`` in the event loop normally lands in the page cache in microseconds, but it
    blocks when the kernel throttles dirty pages or the disk is busy (measured: 2-5 ms of wall
    time for 0.03 ms of CPU in the companion's loop); at 250 Hz that is a missed deadline.
    Here the loop only appends bytes to a buffer; every ``chunk_bytes`` (and on ``flush``) the
    buffer goes to the thread, which writes it (the GIL is released during the system call).
    ``close`` writes what is left and waits for the thread. Write errors are counted, not
    raised: a full disk must not stop a flight.
    """

    def __init__(self, path, chunk_bytes: int = 64 * 1024):
        self.path = path
        self._f = open(path, "wb", buffering=0)
        self._buf = bytearray()
        self._chunk = chunk_bytes
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self.errors = 0
        self.bytes_written = 0
        self._thread = threading.Thread(target=self._run, name=f"log-writer {path}", daemon=True)
        self._thread.start()

    def write(self, data) -> None:
        self._buf += data
        if len(self._buf) >= self._chunk:
            self.flush()

    def flush(self) -> None:
        """Hand what is buffered to the writer thread (returns at once)."""
        if self._buf:
            self._q.put(bytes(self._buf))
            self._buf.clear()

    def _run(self) -> None:
        while True:
            data = self._q.get()
            if data is None:
                return
            view = memoryview(data)
            try:
                while view:
                    n = self._f.write(view)
                    view = view[n:]
                    self.bytes_written += n
            except OSError:
                self.errors += 1

    def close(self) -> None:
        if self._f.closed:
            return
        self.flush()
        self._q.put(None)
        self._thread.join()
        self._f.close()

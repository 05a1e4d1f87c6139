"""The store's per-thread SQLite connections: a thread that ends takes its connection with it. FastAPI's thread pool
(anyio) ends a worker thread idle for 10 s and starts new ones as load comes back, so a store that kept every
connection it opened held one more (with its page cache) for each thread the server ever had. Connections are
counted as this process's open files on the record."""

from __future__ import annotations

import contextlib
import os
import threading
from pathlib import Path

from service.store import Store


def open_connections(store: Store) -> int:
    """This process's file descriptors open on the store's vxp.sqlite3: one per connection."""
    fds = Path(f"/proc/{os.getpid()}/fd")
    count = 0
    for fd in fds.iterdir():
        with contextlib.suppress(OSError):  # closed meanwhile
            count += os.readlink(fd) == str(store.path)
    return count


def _read_in_a_thread(store: Store) -> None:
    thread = threading.Thread(target=store.list_maps)
    thread.start()
    thread.join()


def test_a_thread_that_ended_leaves_no_connection_behind(tmp_path: Path) -> None:
    store = Store(tmp_path)
    try:
        store.list_maps()  # this thread's connection, kept while it lives
        for _ in range(50):
            _read_in_a_thread(store)
        # This thread's, the last ended thread's (closed when the next one opens) and one file SQLite keeps open
        # for reuse after a close while other connections of the process hold locks on it (POSIX locks are per
        # process): 51 when each connection stayed.
        assert open_connections(store) <= 3
        store.create_map("m", "cloud", "exact", "hash", 4)
        assert [m.name for m in store.list_maps()] == ["m"]
    finally:
        store.close()
    assert open_connections(store) == 0


def test_connections_of_live_threads_stay_open_until_close(tmp_path: Path) -> None:
    store = Store(tmp_path)  # opens this thread's connection
    release, ready = threading.Event(), threading.Barrier(9)

    def hold() -> None:
        store.list_maps()
        ready.wait()
        release.wait()
        store.list_maps()  # its connection still works

    threads = [threading.Thread(target=hold) for _ in range(8)]
    for thread in threads:
        thread.start()
    ready.wait()
    try:
        assert open_connections(store) == 9
        _read_in_a_thread(store)  # opening another closes only those of ended threads
        assert open_connections(store) >= 9
    finally:
        release.set()
        for thread in threads:
            thread.join()
        store.close()
    assert open_connections(store) == 0

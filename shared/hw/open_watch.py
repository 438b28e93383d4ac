"""Opens and closes of a device node, as they happen (Linux inotify, through libc).

The firmware twin needs every open of its pty's slave: each one reboots the board. Polling the
pty master for POLLHUP shows only whether some process has the slave open now, so a close
followed at once by an open can go unseen; inotify queues both events.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import struct

from shared.errors import EtdeepcError

IN_OPEN, IN_CLOSE = 0x20, 0x08 | 0x10  # inotify: IN_OPEN; IN_CLOSE_WRITE | IN_CLOSE_NOWRITE
_EVENT = struct.Struct("iIII")  # inotify_event: wd, mask, cookie, len (then len bytes of name)


class OpenWatch:
    """Opens and closes of one path, from inotify (through libc: the standard library has no binding).

    Args:
        path: the file or device node to watch.

    Raises:
        EtdeepcError: no inotify here, or the path cannot be watched.
    """

    def __init__(self, path: str) -> None:
        libc = ctypes.CDLL(ctypes.util.find_library("c"), use_errno=True)
        self.fd = libc.inotify_init1(os.O_NONBLOCK | os.O_CLOEXEC)
        if self.fd < 0:
            raise EtdeepcError(f"no inotify to watch {path} with ({os.strerror(ctypes.get_errno())})")
        if libc.inotify_add_watch(self.fd, path.encode(), IN_OPEN | IN_CLOSE) < 0:
            error = os.strerror(ctypes.get_errno())
            os.close(self.fd)
            raise EtdeepcError(f"cannot watch {path} for opens ({error})")

    def events(self) -> list[int]:
        """The masks of the events queued (``IN_OPEN``, ``IN_CLOSE`` bits), oldest first; [] when none."""
        try:
            data = os.read(self.fd, 4096)
        except BlockingIOError:
            return []
        masks, offset = [], 0
        while offset < len(data):
            _, mask, _, length = _EVENT.unpack_from(data, offset)
            masks.append(mask)
            offset += _EVENT.size + length
        return masks

    def close(self) -> None:
        """Stop watching (closes the inotify fd)."""
        os.close(self.fd)

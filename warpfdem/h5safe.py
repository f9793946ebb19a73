"""The file layer under run.h5: HDF5 writes that survive a kill and a full disk.

HDF5 keeps its state in memory and cannot back out of a failed write: after ENOSPC inside
the library a later flush or close fails again, its objects are left half-closed and the
interpreter crashes at exit. So nothing here lets HDF5 meet a full disk:

- `WriteSession` is one open, append, flush, close of an existing HDF5 file. Before HDF5
  opens it, the bytes the append needs (an estimate with a margin) are allocated at the
  end of the file (posix_fallocate): a full disk is told then, by a plain OSError, with
  the file untouched. HDF5 writes into that space and cuts the file back to what it
  used when it closes. Chunk caching is off (rdcc_nbytes=0), so raw data goes to disk
  inside the write call, not later at a dataset's close.
- If HDF5 fails anyway (the estimate was short, EIO, ...), the session gives HDF5 a
  scratch descriptor in place of the file (memfd) so it can close without further I/O,
  then clears the write mark (`recover`): the file keeps every append closed before.
- Small files (history.csv, the XDMF view and its side files) are made in memory (HDF5
  through an in-memory file object) and written with plain os.write to `<name>.tmp`,
  then renamed; a failure removes the temporary file.

Every failure is a `RunFileError` whose message is one line naming the file (and, for
ENOSPC/EDQUOT/EFBIG, saying the disk may be full).

Also here: the superblock status flags and `recover` (clear the "open for writing" mark of
a file whose writer was killed mid-append, like `h5clear -s`), and the writer lock
(`<run.h5>.lock`, flock()ed for the writer's lifetime: the kernel drops it when the
process dies, which tells a live writer from a dead one).
"""
from __future__ import annotations

import errno
import fcntl
import io
import os
import re
import struct
import tempfile

import h5py


class RunFileError(OSError):
    """run.h5 (or a file beside it) cannot be opened, read or written as asked (the message says why)."""


#: errnos that mean "no room": the message says the disk may be full
DISK_FULL_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EFBIG})
#: bytes reserved on top of an append's raw data for HDF5 metadata (object headers, chunk indexes)
RESERVE_MARGIN = 64 * 1024
#: HDF5 format bounds of run.h5: SWMR needs the 1.10 format at least; "latest" (2.0 with h5py 3.16)
#: writes layout messages that HDF5 1.14 (HDFView, ParaView, older h5py) cannot read
LIBVER = ("v110", "v114")


# ------------------------------------------------------------------------------ errors
def _errno_of(err) -> int | None:
    if isinstance(err, OSError) and err.errno:
        return err.errno
    m = re.search(r"errno = (\d+)", str(err))  # HDF5's "file write failed: ..., errno = 28, ..."
    return int(m.group(1)) if m else None


def _reason(err) -> str:
    """The gist of an exception's message, on one line."""
    text = str(err) or type(err).__name__
    text = text.split("(file write failed", 1)[0].split("(file read failed", 1)[0]
    return " ".join(text.split()).rstrip(" (")


def write_error(path, err, what: str) -> RunFileError:
    """A one-line RunFileError for `what` (e.g. "snapshot append") of `path` failing with `err`."""
    n = _errno_of(err)
    if n in DISK_FULL_ERRNOS:
        out = RunFileError(f"{path}: {what} failed: {os.strerror(n)}; the disk may be full "
                           "(what was written before is kept)")
    else:
        out = RunFileError(f"{path}: {what} failed: {_reason(err)}")
    out.errno = n
    return out


# ------------------------------------------------------------------------------ small files
def write_atomic(path, data: bytes, what: str = "write"):
    """Write `data` to `path` through `<path>.tmp` and a rename (the old file stays until then)."""
    path = os.fspath(path)
    tmp = path + ".tmp"
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        try:
            view = memoryview(data)
            while view:
                view = view[os.write(fd, view):]
        finally:
            os.close(fd)  # may report a deferred write error (NFS)
        os.replace(tmp, path)
    except OSError as err:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise write_error(path, err, what) from None


def h5_image(arrays: dict, libver=None) -> bytes:
    """The bytes of a small HDF5 file holding `arrays` ({name: array}), made in memory."""
    buf = io.BytesIO()
    with h5py.File(buf, "w", libver=libver) as f:
        for k, v in arrays.items():
            f.create_dataset(k, data=v)
    return buf.getvalue()


# ------------------------------------------------------------------------------ HDF5 appends
def _reserve(path, nbytes: int, what: str) -> int:
    """Allocate nbytes past the end of `path` (HDF5 will write there); returns the old size.

    A full disk raises RunFileError with the file as it was. Filesystems without
    fallocate (EOPNOTSUPP) are written without the reservation."""
    try:
        fd = os.open(path, os.O_RDWR)
    except OSError as err:
        raise write_error(path, err, what) from None
    try:
        size = os.fstat(fd).st_size
        if nbytes > 0 and hasattr(os, "posix_fallocate"):
            try:
                os.posix_fallocate(fd, size, int(nbytes))
            except OSError as err:
                if err.errno in (errno.EOPNOTSUPP, errno.EINVAL, errno.ENOSYS, errno.ENODEV):
                    return size
                try:
                    os.ftruncate(fd, size)  # give back what was allocated
                except OSError:
                    pass
                raise write_error(path, err, what) from None
        return size
    finally:
        os.close(fd)


def _truncate(path, size):
    try:
        os.truncate(path, size)
    except OSError:
        pass


def _scratch_fd() -> int:
    if hasattr(os, "memfd_create"):
        return os.memfd_create("warpfdem-abandoned")
    f = tempfile.TemporaryFile()
    fd = os.dup(f.fileno())
    f.close()
    return fd


class WriteSession:
    """`with WriteSession(path, reserve, what) as f:` one append to an existing HDF5 file.

    Opens `path` read-write (libver LIBVER, no HDF5 file locking: a reader holding the
    file must not stop the run; no chunk cache), after reserving `reserve` bytes (see the
    module docstring); on leaving, flushes and closes, which leaves the file closed
    cleanly. The body may switch the file to SWMR mode (`f.swmr_mode = True`) after
    creating datasets, so that a kill mid-append leaves a file `recover` makes whole. An
    HDF5 error in the body or the flush is raised as RunFileError after the file is
    abandoned (see `_abandon`); other exceptions pass through after a normal close.
    Callers must hold the writer lock (`_abandon` clears the write mark).
    """

    def __init__(self, path, reserve: int, what: str = "append"):
        self.path, self.reserve, self.what = os.fspath(path), int(reserve), what
        self.f = None

    def __enter__(self) -> h5py.File:
        size = _reserve(self.path, self.reserve, self.what)
        try:
            self.f = h5py.File(self.path, "r+", libver=LIBVER, locking=False, rdcc_nbytes=0)
        except Exception as err:  # nothing was written: give the reservation back
            _truncate(self.path, size)
            raise write_error(self.path, err, self.what) from None
        return self.f

    def __exit__(self, exc_type, exc, tb):
        f = self.f
        if exc is not None and isinstance(exc, (OSError, RuntimeError)) and not isinstance(exc, RunFileError):
            out = write_error(self.path, exc, self.what)
            exc.__traceback__ = tb = None  # its frames hold datasets of the file
            self._abandon()
            raise out from None
        try:
            f.flush()
        except Exception as err:
            out = write_error(self.path, err, self.what)
            err.__traceback__ = None
            self._abandon()
            raise out from None
        try:
            f.close()  # clears the write mark and cuts the file back to its end of allocation
        except Exception as err:
            raise write_error(self.path, err, self.what) from None
        return False

    def _abandon(self):
        """Close the file after HDF5 failed on it, with no more writes to it.

        HDF5's descriptor is pointed at a scratch memfd first, so the metadata HDF5 still
        holds goes there and closing cannot fail (a failed close leaves HDF5 objects
        half-closed, and the interpreter crashes at exit). The file on disk keeps the
        appends closed before this session, and this session's partial writes where SWMR
        ordering put them; its write mark is then cleared so plain readers open it.
        """
        f = self.f
        try:
            fd = f.id.get_vfd_handle()
            sink = _scratch_fd()
            try:
                os.dup2(sink, fd)
            finally:
                os.close(sink)
        except Exception:
            pass  # not a sec2 descriptor: close as it is
        try:
            f.close()
        except Exception:
            pass
        try:
            recover(self.path, force=True)
        except Exception:
            pass  # read_run clears it later


# ------------------------------------------------------------------ superblock status
_M32 = 0xFFFFFFFF
_SUPER_SIGNATURE = b"\x89HDF\r\n\x1a\n"
FLAG_WRITE = 0x01
FLAG_SWMR_WRITE = 0x04


def _rot(x, k):
    return ((x << k) | (x >> (32 - k))) & _M32


def _lookup3(data: bytes, initval: int = 0) -> int:
    """Bob Jenkins' lookup3 hashlittle, the checksum HDF5 puts on v2/v3 superblocks."""
    n = len(data)
    a = b = c = (0xDEADBEEF + n + initval) & _M32
    i = 0
    w = lambda j: int.from_bytes(data[j:j + 4], "little")  # noqa: E731
    while n > 12:
        a, b, c = (a + w(i)) & _M32, (b + w(i + 4)) & _M32, (c + w(i + 8)) & _M32
        a = (a - c) & _M32; a ^= _rot(c, 4); c = (c + b) & _M32  # noqa: E702
        b = (b - a) & _M32; b ^= _rot(a, 6); a = (a + c) & _M32  # noqa: E702
        c = (c - b) & _M32; c ^= _rot(b, 8); b = (b + a) & _M32  # noqa: E702
        a = (a - c) & _M32; a ^= _rot(c, 16); c = (c + b) & _M32  # noqa: E702
        b = (b - a) & _M32; b ^= _rot(a, 19); a = (a + c) & _M32  # noqa: E702
        c = (c - b) & _M32; c ^= _rot(b, 4); b = (b + a) & _M32  # noqa: E702
        n -= 12
        i += 12
    if n == 0:
        return c
    tail = data[i:i + n] + bytes(12 - n)
    a, b, c = (a + int.from_bytes(tail[0:4], "little")) & _M32, \
        (b + int.from_bytes(tail[4:8], "little")) & _M32, (c + int.from_bytes(tail[8:12], "little")) & _M32
    c ^= b; c = (c - _rot(b, 14)) & _M32  # noqa: E702
    a ^= c; a = (a - _rot(c, 11)) & _M32  # noqa: E702
    b ^= a; b = (b - _rot(a, 25)) & _M32  # noqa: E702
    c ^= b; c = (c - _rot(b, 16)) & _M32  # noqa: E702
    a ^= c; a = (a - _rot(c, 4)) & _M32  # noqa: E702
    b ^= a; b = (b - _rot(a, 14)) & _M32  # noqa: E702
    c ^= b; c = (c - _rot(b, 24)) & _M32  # noqa: E702
    return c


def _superblock(path):
    """(offset, raw bytes, version, size_of_offsets) of the v2/v3 superblock, or None."""
    size = os.path.getsize(path)
    with open(path, "rb") as f:
        base = 0
        while base + 64 <= size:
            f.seek(base)
            head = f.read(64)
            if head[:8] == _SUPER_SIGNATURE:
                version, so = head[8], head[9]
                if version < 2:
                    return base, head, version, so
                n = 12 + 4 * so + 4
                f.seek(base)
                return base, f.read(n), version, so
            base = 512 if base == 0 else 2 * base
    return None


def status_flags(path) -> int:
    """The file-consistency flags of an HDF5 file (0 = closed cleanly or old format)."""
    sb = _superblock(path)
    if sb is None or sb[2] < 3:
        return 0
    return sb[1][11]


def lock_path(path_h5):
    return os.fspath(path_h5) + ".lock"


def writer_alive(path_h5) -> bool | None:
    """True if a RunWriter process holds the file, False if its writer is gone, None if unknown."""
    lock = lock_path(path_h5)
    if os.path.exists(lock):
        return _locked(lock)
    if status_flags(path_h5) & FLAG_SWMR_WRITE:
        return None  # a SWMR writer gives up HDF5's own lock: nothing to tell by
    return _locked(path_h5)  # HDF5 (with file locking) holds a flock() on files it has open for writing


def _locked(path) -> bool:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as err:
        if err.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
            return True
        raise
    finally:
        os.close(fd)  # closing releases a lock we took
    return False


def take_lock(path_h5) -> int:
    """flock() `<path_h5>.lock` for a writer (RunFileError if another process holds it); returns its fd."""
    lock = lock_path(path_h5)
    try:
        fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError as err:
        raise write_error(lock, err, "creating the writer lock") from None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        os.close(fd)
        raise RunFileError(f"{path_h5} is being written by another process") from None
    try:
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
    except OSError as err:
        release_lock(path_h5, fd)
        raise write_error(lock, err, "writing the writer lock") from None
    return fd


def release_lock(path_h5, fd):
    try:
        os.unlink(lock_path(path_h5))
    except FileNotFoundError:
        pass
    os.close(fd)


def recover(path_h5, force: bool = False) -> bool:
    """Clear the "open for writing" mark a killed writer left on run.h5 (like `h5clear -s`).

    Also raises the superblock's end-of-allocation address to the file size, so data
    written after the last superblock flush is addressable. Refuses while the writer is
    alive (or cannot be told dead) unless force=True. Returns True if the file changed.
    """
    sb = _superblock(path_h5)
    if sb is None:
        raise RunFileError(f"{path_h5}: not an HDF5 file")
    base, raw, version, so = sb
    if version < 3 or raw[11] == 0:
        return False
    if not force and writer_alive(path_h5) is not False:
        raise RunFileError(f"{path_h5}: its writer may still be running; not clearing the write mark "
                           "(pass force=True if you know it is dead)")
    stored = struct.unpack("<I", raw[-4:])[0]
    if _lookup3(raw[:-4]) != stored:
        raise RunFileError(f"{path_h5}: superblock checksum mismatch; not touching the file")
    fmt = {4: "<I", 8: "<Q"}[so]
    eoa_at = 12 + 2 * so
    eoa = struct.unpack(fmt, raw[eoa_at:eoa_at + so])[0]
    eof = os.path.getsize(path_h5) - base
    new = bytearray(raw)
    new[11] = 0
    new[eoa_at:eoa_at + so] = struct.pack(fmt, max(eoa, eof))
    new[-4:] = struct.pack("<I", _lookup3(bytes(new[:-4])))
    with open(path_h5, "r+b") as f:
        f.seek(base)
        f.write(new)
        f.flush()
        os.fsync(f.fileno())
    return True

"""Rerun recordings written by crowdlens' own file I/O: a complete ``.rrd`` or one clear error, never a hang.

Rerun 0.41's file sink (``RecordingStream.save``) blocks once its writer thread has failed: measured on a
full disk, ``crowdlens evaluate`` hung for good in the stream's final ``flush()``; a flush with a timeout
raises, but the ``disconnect()`` after it blocked as well, and ``disconnect()`` alone returns while the
truncated file would be renamed into place as complete. So Rerun never writes a file here: a recording
streams into memory (:func:`memory_recording`) and :func:`write_rrd` writes the encoded bytes (the same
layout ``save`` writes, footer included; ``rerun rrd verify`` passes) atomically with Python's I/O, whose
failures are ordinary ``OSError`` s naming the file.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING

from crowdlens.provenance import atomic_write_bytes

if TYPE_CHECKING:
    import rerun as rr
    import rerun.blueprint as rrb

FLUSH_TIMEOUT_S = 60.0
"""How long encoding a recording's last messages may take (seconds); it takes milliseconds."""


@contextmanager
def memory_recording(
    application_id: str, recording_id: str, *, blueprint: rrb.Blueprint | None = None, send_properties: bool = True
) -> Iterator[tuple[rr.RecordingStream, rr.BinaryStream]]:
    """A recording stream whose encoded bytes collect in memory, with ``blueprint`` as its default (if given).

    The block logs to it and ends with :func:`write_rrd`. If the block fails (an interrupt, an error
    while logging) the recording is discarded quietly: a stream dropped with bytes unread makes
    Rerun print "Dropping data in BinaryStreamStorage" on stderr, after crowdlens' own one line.
    """
    import rerun as rr

    rec = rr.RecordingStream(application_id, recording_id=recording_id, send_properties=send_properties)
    stream = rr.binary_stream(recording=rec)
    try:
        if blueprint is not None:
            rec.send_blueprint(blueprint, make_active=False, make_default=True)
        yield rec, stream
    except BaseException:
        _read_to_end(rec, stream)
        raise


def _read_to_end(rec: rr.RecordingStream, stream: rr.BinaryStream) -> bytes:
    """Close ``rec`` and return every byte it encoded into ``stream``."""
    data = stream.read(flush=True, flush_timeout_sec=FLUSH_TIMEOUT_S) or b""
    rec.disconnect()
    return data + (stream.read(flush=False) or b"")  # whatever closing the stream added


def write_rrd(rec: rr.RecordingStream, stream: rr.BinaryStream, path: str | Path, *, private_directory: bool = False) -> Path:
    """End ``rec`` and write everything it logged to ``path`` as one ``.rrd`` file, atomically.

    Args:
        rec, stream: from :func:`memory_recording` (inside its block); ``rec`` is closed and takes no more data.
        path: the file; its directory is created.
        private_directory: see :func:`crowdlens.provenance.atomic_path`.

    Streams closed before this one are released (:func:`release_recordings`).

    Raises:
        OSError: the file could not be written (a full disk …); nothing is left at ``path``.
    """
    data = _read_to_end(rec, stream)
    final = Path(path)
    atomic_write_bytes(final, data, private_directory=private_directory)
    release_recordings()
    return final


def release_recordings() -> None:
    """End the native threads and buffers of recording streams that are no longer used.

    The Rerun SDK (0.41) keeps two threads and about 1 MB alive per closed ``RecordingStream``
    until this sweep runs (measured: 1200 episode recordings grew one process by 1.2 GB and 2400
    threads; with the sweep after each, by 150 MB and no threads).
    """
    import rerun_bindings

    rerun_bindings.flush_and_cleanup_orphaned_recordings()

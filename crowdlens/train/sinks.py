"""Training output: metric sinks, the metrics log, running means, the progress bar and phase timers.

A training loop hands ``(step, {name: value})`` rows to a ``MetricsLog``, which keeps them (they
are part of a resumable state) and forwards them to injected sinks. ``ParquetSink`` writes the
long table (step, name, value) with provenance in the parquet metadata; ``RerunSink`` writes the
time series to a ``.rrd`` recording. Both write once, atomically, on ``close``. The optional
``TensorBoardSink`` (``--tensorboard DIR`` on the train commands) writes event files as it goes.
"""

from __future__ import annotations

import contextlib
import json
import logging
import time
from collections import defaultdict
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any, Protocol

import polars as pl
import torch

from crowdlens.provenance import write_parquet_bytes
from crowdlens.rrd import memory_recording, write_rrd

logger = logging.getLogger(__name__)

MetricRow = tuple[int, str, float]
"""(step, name, value): one entry of the long metrics table."""


class MetricSink(Protocol):
    """Receives metrics as they are logged."""

    def write(self, step: int, metrics: Mapping[str, float]) -> None: ...

    def close(self) -> None: ...


class NullSink:
    """Discards everything."""

    def write(self, step: int, metrics: Mapping[str, float]) -> None:
        del step, metrics

    def close(self) -> None:
        return None


class ParquetSink:
    """Collects rows and writes ``path`` (columns step i64, name str, value f64) on close.

    The metadata of the parquet file holds ``crowdlens/manifest`` (the run's provenance JSON).
    """

    def __init__(self, path: str | Path, manifest: Mapping[str, Any]) -> None:
        self.path = Path(path)
        self._manifest = json.dumps(manifest, sort_keys=True)
        self._rows: list[MetricRow] = []

    def write(self, step: int, metrics: Mapping[str, float]) -> None:
        self._rows.extend((step, name, float(value)) for name, value in metrics.items())

    def close(self) -> None:
        frame = metrics_frame(self._rows)
        write_parquet_bytes(frame, self.path, metadata={"crowdlens/manifest": self._manifest})


class RerunSink:
    """Collects rows and writes them on close as a Rerun recording of scalar time series.

    One entity per metric name (``train/cql/td_loss`` …) on the ``step`` sequence timeline,
    sent with ``send_columns`` through an explicit ``RecordingStream``.
    """

    def __init__(self, path: str | Path, recording_id: str) -> None:
        self.path = Path(path)
        self.recording_id = recording_id
        self._series: dict[str, list[tuple[int, float]]] = defaultdict(list)

    def write(self, step: int, metrics: Mapping[str, float]) -> None:
        for name, value in metrics.items():
            self._series[name].append((step, float(value)))

    def close(self) -> None:
        import rerun as rr  # heavy import, only when a recording is written

        with memory_recording("crowdlens", self.recording_id) as (rec, stream):
            for name in sorted(self._series):
                points = self._series[name]
                rec.send_columns(
                    name,
                    indexes=[rr.TimeColumn("step", sequence=[p[0] for p in points])],
                    columns=rr.Scalars.columns(scalars=[p[1] for p in points]),
                )
            write_rrd(rec, stream, self.path)


class TensorBoardSink:
    """Writes every metric as a TensorBoard scalar (``tensorboard --logdir DIR``) as it is logged.

    Through ``torch.utils.tensorboard.SummaryWriter`` (tensorboard is installed with nflows). Tags
    are the metric names (``train/cql/td_loss`` …), which TensorBoard groups by their first part.
    Unlike the Parquet and Rerun sinks it writes as the training goes, so a running training
    can be watched; a resumed run replays its earlier rows into a new event file of the same
    directory.
    """

    def __init__(self, log_dir: str | Path) -> None:
        from torch.utils.tensorboard import SummaryWriter  # imports tensorboard: only when asked for

        self.log_dir = Path(log_dir)
        self._writer = SummaryWriter(log_dir=str(self.log_dir))

    def write(self, step: int, metrics: Mapping[str, float]) -> None:
        for name, value in metrics.items():
            self._writer.add_scalar(name, float(value), global_step=step)

    def close(self) -> None:
        self._writer.flush()
        self._writer.close()


def metrics_frame(rows: Sequence[MetricRow]) -> pl.DataFrame:
    """The long metrics table, sorted by (step, name)."""
    frame = pl.DataFrame(
        {"step": [r[0] for r in rows], "name": [r[1] for r in rows], "value": [r[2] for r in rows]},
        schema={"step": pl.Int64, "name": pl.String, "value": pl.Float64},
    )
    return frame.sort(["step", "name"], maintain_order=True)


class MetricsLog:
    """Fans metrics out to sinks and keeps every row (a resumed run replays them)."""

    def __init__(self, sinks: Sequence[MetricSink]) -> None:
        self._sinks = list(sinks)
        self.rows: list[MetricRow] = []
        self.last: dict[str, float] = {}

    def write(self, step: int, metrics: Mapping[str, float]) -> None:
        """Record ``metrics`` at ``step`` and forward them."""
        values = {name: float(value) for name, value in metrics.items()}
        self.rows.extend((step, name, value) for name, value in values.items())
        self.last.update(values)
        for sink in self._sinks:
            sink.write(step, values)

    def replay(self, rows: Sequence[MetricRow]) -> None:
        """Forward rows of an earlier, interrupted run as if they had just been logged."""
        by_step: dict[int, dict[str, float]] = defaultdict(dict)
        for step, name, value in rows:
            by_step[int(step)][str(name)] = float(value)
        for step in sorted(by_step):
            self.write(step, by_step[step])

    def close(self) -> None:
        """Close every sink (writes the files)."""
        for sink in self._sinks:
            sink.close()


class RunningMeans:
    """Sums of detached scalar tensors between log rows (one ``.item()`` per name per row)."""

    def __init__(self) -> None:
        self._sums: dict[str, torch.Tensor] = {}
        self._count = 0

    def add(self, values: Mapping[str, torch.Tensor]) -> None:
        for name, value in values.items():
            value = value.detach()
            self._sums[name] = self._sums[name] + value if name in self._sums else value.clone()
        self._count += 1

    def pop(self) -> dict[str, float]:
        """The means since the last ``pop``, then reset."""
        means = {name: float(total) / max(self._count, 1) for name, total in self._sums.items()}
        self._sums, self._count = {}, 0
        return means


# --------------------------------------------------------------------------- run-time plumbing


class PhaseTimer:
    """Wall-clock seconds spent per named phase (forward, backward, optimizer, labels …)."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = defaultdict(float)

    @contextlib.contextmanager
    def __call__(self, phase: str) -> Iterator[None]:
        start = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[phase] += time.perf_counter() - start

    def absorb(self, other: PhaseTimer) -> None:
        """Add another timer's seconds (e.g. of a worker thread) to this one's."""
        for phase, seconds in other.seconds.items():
            self.seconds[phase] += seconds

    def as_dict(self) -> dict[str, float]:
        return dict(self.seconds)


class TrainProgress:
    """A rich progress bar on stderr (a no-op when disabled)."""

    def __init__(self, description: str, total: int, *, enabled: bool, completed: int = 0) -> None:
        self._enabled = enabled
        self._progress: Any = None
        self._task: Any = None
        self._description = description
        self._total = total
        self._completed = completed

    def __enter__(self) -> TrainProgress:
        if self._enabled:
            from rich.console import Console
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

            self._progress = Progress(
                TextColumn("{task.description}"),
                BarColumn(),
                MofNCompleteColumn(),
                TimeRemainingColumn(),
                TextColumn("{task.fields[status]}"),
                console=Console(stderr=True),
                transient=False,
            )
            self._progress.start()
            self._task = self._progress.add_task(self._description, total=self._total, completed=self._completed, status="")
        return self

    def update(self, completed: int, status: str = "") -> None:
        """Move the bar to ``completed`` steps with a short status text."""
        if self._progress is not None:
            self._progress.update(self._task, completed=completed, status=status)

    def __exit__(self, *exc: object) -> None:
        if self._progress is not None:
            self._progress.stop()


def format_status(metrics: Mapping[str, float], names: Sequence[str]) -> str:
    """A compact ``short=value`` status line of the given metric names."""
    parts = []
    for name in names:
        if name in metrics:
            parts.append(f"{name.rsplit('/', 1)[-1]}={metrics[name]:.4g}")
    return " ".join(parts)

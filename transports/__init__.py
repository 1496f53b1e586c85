"""transports: Zenoh, CAN (python-can + cantools) and file replay sources/sinks. No model code.

One small interface (``base.Source`` / ``base.Sink``: open, ``recv(timeout)`` / ``send``,
close, context managers), the frame types (``frames``), the versioned wire format
(``wire``, documented in docs/wire-format.md) and back-ends registered by name and imported
lazily (``make_source("can", ...)``, ``make_sink("zenoh", ...)``): a missing driver fails
only for its back-end, with ``hit.errors.TransportUnavailable``.

Back-ends: ``zenoh_io`` (Zenoh sources/sinks, ``EmbeddedRouter``), ``can_ars408`` (ARS408
radar on any python-can bus), ``replay`` (loader files and CAN logs), ``inproc`` (in-process
channel), ``file_io`` (file / stdout sinks). ``publish`` forwards a source into a sink
(``python -m transports.publish RECORDING --connect tcp/127.0.0.1:PORT``).

This package imports only numpy and hit.* eagerly; zenoh, python-can and cantools are
imported by their back-end modules.
"""
from .base import SINKS, SOURCES, Sink, Source, make_sink, make_source
from .frames import (
    DT_S, HORIZON, MAX_MODES, N_FIELDS, POINT_FIELDS, Diagnostics, FrameError, ObjectPrediction,
    PredictionFrame, TrackFrame,
)

__all__ = ["DT_S", "HORIZON", "MAX_MODES", "N_FIELDS", "POINT_FIELDS", "SINKS", "SOURCES", "Diagnostics",
           "FrameError", "ObjectPrediction", "PredictionFrame", "Sink", "Source", "TrackFrame", "make_sink",
           "make_source"]

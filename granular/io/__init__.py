"""HDF5 input and output beyond the sample file: the event log of a run.

:class:`EventLog` is an analyser (registered as ``eventlog``) that writes a run;
:func:`read_eventlog`, :func:`read_header` and :func:`read_checkpoint` read it back.
The layout is documented in ``docs/hdf5.md``.
"""

from granular.io.eventlog import (
    SCHEMA,
    SCHEMA_VERSION,
    EventLog,
    EventLogData,
    read_checkpoint,
    read_eventlog,
    read_header,
)

__all__ = ["SCHEMA", "SCHEMA_VERSION", "EventLog", "EventLogData", "read_checkpoint",
           "read_eventlog", "read_header"]

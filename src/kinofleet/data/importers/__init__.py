"""Importers of real vehicle logs (ROS 1 / ROS 2 bags, CSV) into fleet datasets (docs/protocol.md §3, docs/import.md).
May import the rest of ``kinofleet.data`` and ``kinofleet.backends``, ``.errors``, ``._version``; no learning code.

A real log is two streams — poses (with optional velocities) and commands — at whatever rates
the robot recorded them. Every importer reads its format into the same two containers,
:class:`~kinofleet.data.importers.resample.PoseStream` and
:class:`~kinofleet.data.importers.resample.CommandStream`, and
:func:`~kinofleet.data.importers.resample.resample` turns them into fleet-dataset rows at 20 Hz:

- :mod:`kinofleet.data.importers.bag` — ROS 1 ``.bag``, ROS 2 sqlite3 and MCAP bags via ``rosbags``;
- :mod:`kinofleet.data.importers.csvlog` — CSV exports;
- :mod:`kinofleet.data.importers.extract` — bulk extraction of numeric fields from serialised messages;
- :mod:`kinofleet.data.importers.commands` — steering/speed command normalisation;
- :mod:`kinofleet.data.importers.resample` — interpolation, gap splitting and cutting into trajectories;
- :mod:`kinofleet.data.importers.common` — source-file records (sha256), the result type, shared checks.

This package imports nothing heavy at import time; ``rosbags`` and ``pyarrow`` load on first use.
"""

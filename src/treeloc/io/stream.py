"""Surveys read in chunks (a :class:`treeloc.pipeline.PointStream` for every survey form).

:func:`open_stream` reads and checks what a survey needs before its points: the trajectory (a
points file's ``trajectory.csv``, a bag's poses), the origin, the sensor side where it is given.
The points then come chunk by chunk from ``chunks()``, each time from the start of the file:

* LAS/LAZ: :class:`treeloc.io.las.LasChunks` (``laspy``'s chunk iterator; lazrs decodes each
  chunk in parallel where it can), so at most :data:`treeloc.io.las.CHUNK_POINTS` points are
  decoded at a time;
* ROS bags: :func:`treeloc.io.bag.iter_bag`, scans placed a few at a time; the sensor side
  (from the mounting) is known once the first scans are placed;
* PLY and PCD: read whole (their readers have no chunked form) and handed on in chunks.

The checks are those of :func:`treeloc.io.survey.load_survey`, with the same one-line errors:
those of the points (coordinates, distance from the trajectory, times outside its span) are
counted over the whole file and reported at its end (no chunk is handed on after the first
point that fails one).
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from treeloc.errors import InputError
from treeloc.io.survey import (
    SurveyForm,
    SurveySource,
    _check_bag_options,
    as_source,
    bag_path,
    count_outside_trajectory,
    outside_error,
    resolve_survey,
    survey_form,
    survey_trajectory,
)
from treeloc.io.validate import (
    check_points,
    check_trajectory,
    count_far_from_trajectory,
    far_from_trajectory_error,
)
from treeloc.survey import Trajectory

Chunk = tuple[NDArray[np.float64], NDArray[np.float64]]


class FileStream:
    """A points file (LAS/LAZ, PLY, PCD) and its trajectory, as a point stream.

    Attributes
    ----------
    trajectory : relative to ``origin``. origin : (3,) the first position rounded to the metre.
    sensor_side : +1 right (default), -1 left. sources : the two files.
    n_chunks : chunks of a LAS/LAZ file, None for the others.
    decoding_cores : cores the reading keeps busy until its last chunk: 1 for a LAZ file (its
        decoder, a child process or a thread, decodes on one core), 0 for the others.
    """

    def __init__(self, src: SurveySource, chunk_points: int | None = None) -> None:
        from treeloc.io.las import CHUNK_POINTS, LasChunks, LazDecoder

        self.points_path, self.traj_path = resolve_survey(src.path, src.trajectory)
        self.chunk_points = chunk_points or CHUNK_POINTS
        # A LAZ file's points are decoded from now on (by a child process, or a thread), while
        # the trajectory is read and the caller imports what it needs (problems are reported
        # as before, below).
        decoder = LazDecoder.start(self.points_path, self.chunk_points)
        self.decoding_cores = 0 if decoder is None else 1
        try:
            self.trajectory, self.origin = survey_trajectory(self.traj_path)
            self.sensor_side = 1 if src.sensor_side is None else src.sensor_side
            self.sources = (str(self.points_path), str(self.traj_path))
            self._las: LasChunks | None = None
            self.n_chunks: int | None = None
            if self.points_path.suffix.lower() in (".las", ".laz"):
                self._las = LasChunks(self.points_path, self.origin, self.chunk_points, decoder)
                self.n_chunks = len(self._las)
        except BaseException:
            if decoder is not None:
                decoder.close()
            raise

    def _raw(self) -> Iterator[Chunk]:
        if self._las is not None:
            yield from self._las
            return
        from treeloc.io.clouds import read_point_file

        xyz, t, _ = read_point_file(self.points_path, origin=self.origin)
        check_points(self.points_path, xyz, self.origin)
        for a in range(0, t.shape[0], self.chunk_points):
            yield xyz[a : a + self.chunk_points], t[a : a + self.chunk_points]

    def chunks(self) -> Iterator[Chunk]:
        """The points, ``(xyz (n, 3), gps_time (n,))`` float64 chunks in file order.

        The checks of :func:`treeloc.io.survey.load_survey` are made over the whole file: once
        a chunk fails one, no further chunk is handed on and its InputError (counting over
        the whole file, in ``load_survey``'s order) is raised at the end.
        """
        n_points = n_far = n_outside = 0
        for xyz, t in self._raw():
            n_points += t.shape[0]
            bounds = self._las.chunk_bounds if self._las is not None else None
            n_far += count_far_from_trajectory(xyz, self.trajectory, bounds)
            n_outside += count_outside_trajectory(t, self.trajectory)
            if not (n_far or n_outside):
                yield xyz, t
        if n_far:
            raise far_from_trajectory_error(self.points_path, n_far, n_points, self.traj_path)
        if n_outside:
            raise outside_error(
                self.points_path, n_outside, n_points, self.trajectory, self.traj_path
            )


class BagStream:
    """A ROS 1 or ROS 2 bag as a point stream (its poses are read on construction).

    Attributes
    ----------
    trajectory : the body's poses relative to ``origin``. origin : (3,).
    sensor_side : ``--sensor-side`` if given, else the mounting's once the first scans are
        placed (None before). sources : the bag's files. report : what was found
        (:class:`treeloc.io.bag.BagReport`), complete after ``chunks()``. n_chunks : None.
    """

    n_chunks = None

    def __init__(self, src: SurveySource) -> None:
        from treeloc.io.bag import bag_files

        if src.trajectory is not None:
            raise InputError(src.path, "a ROS bag holds its own poses; drop -t")
        self.path = bag_path(src.path)
        self._options = (src.scan_topic, src.odom_topic, src.extrinsic)
        self._given_side = src.sensor_side
        self.sensor_side: int | None = src.sensor_side
        self.sources = tuple(str(p) for p in bag_files(self.path))
        self._open: Iterator[object] | None = self._start()

    def _start(self) -> Iterator[object]:
        from treeloc.io.bag import BagStart, iter_bag

        it = iter_bag(self.path, *self._options)
        start = next(it)
        assert isinstance(start, BagStart)
        check_trajectory(self.path, start.trajectory)
        self.trajectory: Trajectory = start.trajectory
        self.origin: NDArray[np.float64] = start.origin
        self.report = start.report
        return it

    def chunks(self) -> Iterator[Chunk]:
        """The placed returns, ``(xyz (n, 3), time (n,))`` float64 chunks in the order read."""
        from treeloc.io.bag import BagChunk

        it, self._open = (self._open or self._start()), None
        n_points = n_far = 0
        for c in it:
            assert isinstance(c, BagChunk)
            if self.sensor_side is None and c.sensor_side is not None:
                self.sensor_side = c.sensor_side
            n_points += c.time.shape[0]
            n_far += count_far_from_trajectory(c.xyz, self.trajectory)
            if not n_far:
                yield c.xyz, c.time
        if n_far:
            raise far_from_trajectory_error(self.path, n_far, n_points, self.path)
        if self._given_side is None:
            self.sensor_side = self.report.sensor_side


def open_stream(
    survey: str | Path | SurveySource,
    trajectory: str | Path | None = None,
    sensor_side: int | None = None,
    *,
    chunk_points: int | None = None,
) -> FileStream | BagStream:
    """A survey in any form as a point stream, for :func:`treeloc.pipeline.map_survey_stream`.

    Parameters
    ----------
    survey, trajectory, sensor_side : as :func:`treeloc.io.survey.load_survey` takes them.
    chunk_points : points per chunk of a points file (default
        :data:`treeloc.io.las.CHUNK_POINTS`); a bag's chunks are its reader's.

    Raises
    ------
    InputError : as :func:`treeloc.io.survey.load_survey` (the trajectory, the header, the bag's
        poses here; the points' problems while the chunks are read).
    """
    src = as_source(survey, trajectory, sensor_side)
    form = survey_form(src.path, src.trajectory)
    _check_bag_options(src, form)
    if form in (SurveyForm.ROS1_BAG, SurveyForm.ROS2_BAG):
        return BagStream(src)
    return FileStream(src, chunk_points)

"""Experiments at fleet scale: bags × parameter sets × seeds, run on a process pool or a Dask cluster, resumable.

* :mod:`.experiment` reads and validates an experiment file (``docs/evaluate.md``) and expands it into
  :class:`~.experiment.Task` objects, each keyed by a hash of what decides its result;
* :mod:`.runner` runs one task (:func:`~.runner.run_task`, calling :func:`lie_estimation.pipelines.replay.replay` or
  :func:`lie_estimation.pipelines.smooth.smooth_bag`), stores each result as one JSON file as it finishes
  (:class:`~.runner.ResultStore`), and drives the tasks through an executor (:func:`~.runner.execute`);
* :mod:`.report` aggregates the stored results into ``summary.csv``, ``summary.md``, ``tasks.csv`` and plots, and
  compares two result directories.

ROS-free; ``dask.distributed`` is imported only when a scheduler address is given.
"""

from .experiment import Experiment, ExperimentError, Task, load_experiment
from .report import compare, write_report
from .runner import Outcome, ResultStore, execute, run_task

__all__ = ["Experiment", "ExperimentError", "Task", "load_experiment", "ResultStore", "Outcome", "execute",
           "run_task", "write_report", "compare"]

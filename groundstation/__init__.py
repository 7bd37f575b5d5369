"""The ground station: the higher-level controller and the operator's tools (``swarm-gs``).

- :mod:`groundstation.allocator`: destinations and formations of groups after a split or merge;
- :mod:`groundstation.controller`: the controller that answers the vehicles' group changes with
  assignments (``swarm-gs run``);
- :mod:`groundstation.monitor`: the live dashboard and plain-text snapshots;
- :mod:`groundstation.replay`: re-running the controller on a recording (``replay --verify``);
- :mod:`groundstation.report`: ``trajectories.png`` and the summary of a run folder;
- :mod:`groundstation.cli`: the ``swarm-gs`` command line.
"""

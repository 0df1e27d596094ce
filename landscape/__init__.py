"""The ``landscape`` application: the console script and everything with argv, files, Rerun views,
Markdown reports, process pools or a cluster.

The four libraries beneath it know nothing of it: ``dynamics`` (the simulator), ``telemetry`` (the
recording format, writers and readers), ``agents`` (the learners and the ways in for other people's
agents) and ``analysis`` (recordings in, arrays and dataclasses out). Here:

- :mod:`landscape.cli` and :mod:`landscape.commands` — one subcommand a module;
- :mod:`landscape.planner` — (configuration, seed) trials into lockstep groups, for the study and
  the sweep alike;
- :mod:`landscape.study` (the paper's experiment and its report), :mod:`landscape.sweep` with
  :mod:`landscape.sweep_file`;
- :mod:`landscape.analyze`, :mod:`landscape.compare` — analyses written as ``.rrd``, ``.npz``, ``.md``;
- :mod:`landscape.views` (Rerun), :mod:`landscape.reports` (Markdown);
- :mod:`landscape.ray_cluster`, :mod:`landscape.ray_analysis` — the Ray executor.
"""

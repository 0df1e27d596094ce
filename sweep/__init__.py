"""``landscape sweep``: configurations × seeds trained and analysed as Ray tasks.

Modules: ``config`` (the sweep file, validated before anything runs), ``run`` (trials as Ray tasks,
the manifest, retries of killed workers, resume), ``report`` (``sweep.md`` with bootstrap intervals),
``cli``. Ray is imported only when a sweep runs (the optional extra ``rl-landscape[ray]``).
"""

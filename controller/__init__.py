"""SinuSim's numerics: models, estimation, MPC and its solvers, simulation, assessment.

Pure numerics (no I/O, no threads, no web); usable from a notebook. The
groups, each exporting its public names, from the bottom up:

- ``paper``, ``validation``: the paper's numbers (one place, with their
  equation or table) and argument checks;
- ``models``: the tissue law, the device and arm plant, the virtual tool,
  the tracking model;
- ``estimation``: the robust switched observer and the arm identification;
- ``mpc``: the quasi-min-max MPC (the cvxpy reference and its online
  solvers) and the PD baseline;
- ``assessment``: trial metrics;
- ``params``, ``stack``: the tunable parameter groups and the online
  pipeline of one tick;
- ``simulation``: the closed-loop simulator, operator profiles and the
  reproduction's computations.

The import-linter contracts in pyproject.toml hold these layers.
"""

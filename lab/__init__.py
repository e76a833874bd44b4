"""The workstation's lab: flying missions against a local SITL, replaying flights, reports, evaluation.

The lab runs on the workstation only, never on the companion computer. It sits above the three layers
(and the test harness) and imports them all: `sim` (the SITL it starts and forks, the ground truth it
measures), `policy` (the bundles it evaluates) and `bridge` (the program it flies and replays). Nothing
in `sim`, `policy` or `bridge` imports it, so the companion computer's install never needs it
(tests/test_bridge_noimport.py).

* `lab.local_flight`: one mission flown by the bridge against a SITL started on this machine
  (`LocalSitlFlight`), the SITL's arguments built in one place; `snakefly fly`, the full-pipeline
  evaluation and benchmarks/bridge.py fly through it.
* `lab.truth`: the route-following segment of a flight from the SITL's ground-truth log.
* `lab.cli`: the `snakefly fly` and `snakefly replay` commands and the hooks of `snakefly evaluate
  --pipeline full`.
* `lab.evaluate_full`: seeded trials through SITL + MAVLink + bridge, spread over worker processes;
  `lab.full_trial` is one such trial, as a worker process flies it.
* `lab.cluster`: where trials and training runs execute: worker processes here, or tasks on a Ray cluster
  (`--cluster`); `lab.evaluate_env` sends `snakefly evaluate --pipeline env` there.
* `lab.sweep`: `snakefly sweep`, one training run per seed in parallel, chosen on validation scenes.
* `lab.sitl_fork`: SITL processes forked from a warm server (each trial's SITL without the start-up cost).
* `lab.replay`, `lab.replay_inputs`, `lab.report`: re-running a flight's EKF, depth and actor on its log (and
  reading what the log holds); the report folder.
* `lab.reproduce`: `snakefly reproduce`, the paper's Tables I and II from trained or shipped actors
  (planning, training, trials by either pipeline, statistics, tables, command line: one module each).
"""

"""`snakefly reproduce`: the paper's Tables I and II, from trained or shipped actors, with 95 % intervals.

    snakefly reproduce paper --out runs/paper                          # train the models, evaluate, write tables
    snakefly reproduce paper --out runs/paper --use-shipped            # policy/actors/NAME.snakefly instead
    snakefly reproduce table1 --out runs/t1 --use-shipped --pipeline env --trials 20

The modules, each building on the ones before it:

* `lab.reproduce.paper`: the paper's tables as published (scenes, models, titles, numbers).
* `lab.reproduce.plan`: what a run does: its settings (`ReproduceConfig`), the models of the chosen
  tables (`plan_models`; shallow_vec is trained and evaluated as wo_smooth) and the output layout.
* `lab.reproduce.actors`: each model's actor: a shipped bundle checked against its model, or a training
  run (new, reused or resumed), the runs in parallel on `lab.cluster`'s executor as `snakefly sweep` runs its
  seeds (worker processes here, or Ray tasks with --cluster).
* `lab.reproduce.trials`: one model's evaluation on TS1-TS3 by either pipeline (full: `lab.evaluate_full`;
  env: `policy.evaluate` in a worker pool), its trials.csv, and reuse of a complete evaluation.
* `lab.reproduce.stats`: a table cell's statistics from its trial rows (Wilson and Student-t 95 % intervals).
* `lab.reproduce.tables`: results.json's tables and results.md, beside the paper's numbers.
* `lab.reproduce.run`: the whole run (`reproduce`), Ctrl-C and resume, results.json's header.
* `lab.reproduce.cli`: the command line (`register`, `config_from_args`, `run_command`).

`--out DIR` holds everything:

    results.md                      both tables beside the paper's numbers (what is committed as docs/results.md)
    results.json                    the same numbers, the settings, machine, versions, and each model's facts
    eval/<model>/trials.csv         one row per trial (and, full pipeline, results.md/json and trials/<logs>)
    eval/<model>/reproduce.json     written last: marks the evaluation complete, with its settings
    runs/<model>/                   the `snakefly train` run of each model (without --use-shipped)

docs/reproduce.md is the user's page.
"""

"""The `preflow` commands of the trainer, one module each, in the one shape every command and benchmark has
(trainer/command_runner.py): `add_arguments(parser)` and `run(args) -> dict`, which only turns the arguments into
a call of a typed function (`train(cfg)`, `evaluate(policy, ...)`, ...), so commands compose as functions.
`trainer/cli.py` lists them, each with its one-line help, beside the studies' and preflow_ros's commands.

May import: the trainer and its studies."""

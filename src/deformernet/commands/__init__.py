"""Every `deformernet` subcommand, one module per command (`deformernet evaluate mp` is
`commands/evaluate_mp.py`). Each holds the command's `main(argv)`: it parses the command's
config dataclass (`deformernet.config.parse_command`), calls the library function that does the
work and prints the summary; `cli.py` names them. The commands that are not experiments (demo,
adapt, show-object, predict, servo, servo-video, export-model) keep their config here too."""

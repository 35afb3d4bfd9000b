"""User-facing commands that are not experiments: demo, show-object, predict, servo,
servo-video and export-model. Each is a config dataclass and a run function; `cli.py` names
them."""

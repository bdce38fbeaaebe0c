"""`python -m cbrlhf`: the command-line interface, as the `cbrlhf` command."""

from cbrlhf.cli import app

app(prog_name="cbrlhf")

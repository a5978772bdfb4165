"""``python -m delayfleet.launch``: the CLI (how the supervisor starts its children)."""

from delayfleet.launch.cli import main

main()

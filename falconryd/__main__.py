"""`python -m falconryd` is the `falconryd` command."""

from falconryd.cli import main

raise SystemExit(main())

"""CLI subcommands that belong to no single feature package."""

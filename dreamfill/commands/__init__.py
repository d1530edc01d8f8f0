"""CLI commands, one module per pipeline stage; `dreamfill.cli` registers them."""

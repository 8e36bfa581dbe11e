"""One-off diagnostics, each the answer to one question of the notebook (README.md here)."""

"""A cell's fine-tuned model to a served model directory: ``mmrnet release-cell`` (cli.py)."""

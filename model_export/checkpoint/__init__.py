"""Trainer checkpoints: ``meta`` reads what a run says (no model, torch only to read the file);
``load`` builds the trained model (torch)."""

"""Trainer checkpoints and weights files: ``meta`` reads what a run says (no model, torch only to
read the file); ``load`` builds the trained model (torch); ``weights`` writes and reads the
compact float16 weights file and recovers the weights of an ONNX export (torch)."""

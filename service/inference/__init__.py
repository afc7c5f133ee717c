"""Model runtime for the service: onnxruntime only, never torch."""

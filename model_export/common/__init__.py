"""What the whole torch side shares, torch-free: the contract's conditions and the map from the
words used before them (``conditions``), typed records to JSON and back (``plain``), and the
machine a job runs on (``machine``)."""

"""Training behind ``mmrnet train`` (``cli``) and the study: ``schedule`` holds the schedule and
settings (``Profile``, ``PROFILES``, ``TrainSettings``; no torch), ``loop`` the ``Trainer``
(torch)."""

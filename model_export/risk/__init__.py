"""Fitting and measuring the pick-risk model (``mmrnet fit-risk``); the service's side of it,
features and evaluation, is ``service.perception.risk``."""

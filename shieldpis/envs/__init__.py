"""Environments: the reference merge env on highway-env and its PettingZoo view."""

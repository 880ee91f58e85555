"""Thesis chapter 3: the Bayesian impedance model, its metrics, the simulation and experiment analyses."""

"""Learned policies as drivers: the residual control policy and the trajectory planner's driver.

They sit above the models they run and below the training that makes them
(:mod:`jaxrace.learn` trains an RCP through :mod:`jaxrace.policies.rcp`'s
control law). The driver registry names them (``"rcp"``, ``"learned"``)
and imports their modules the first time they are asked for.
"""

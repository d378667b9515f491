"""Mathematical core of mmctl: plant models, ISM, reduction, min-max MPC, QP and simulator.

Nothing in this package reads or writes files or knows about the command line.
"""

"""Evaluation: closed-loop rollouts in simulation, success statistics, reports, plots and videos."""

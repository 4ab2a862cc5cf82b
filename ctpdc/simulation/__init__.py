"""Pipeline stage 7: desired trajectories, closed-loop simulation, metrics, plots, the paper's demo.

Sign convention: e = q_d − q, ė = v_d − v, ē = [e; ė].
"""

from .demo import DemoResult, run_demo
from .metrics import TrackingMetrics, tracking_metrics
from .noise import GaussianNoise, Noise, PaperNoise, UniformNoise, noise_from_config
from .plots import plot_errors, plot_torques, plot_tracking
from .simulator import SimulationLog, SlowRateWarning, simulate
from .trajectory import QuinticTrajectory, SineTrajectory, Trajectory, paper_trajectory, trajectory_from_config

__all__ = ["simulate", "SimulationLog", "Trajectory", "SineTrajectory", "QuinticTrajectory", "paper_trajectory",
           "Noise", "PaperNoise", "GaussianNoise", "UniformNoise", "TrackingMetrics", "tracking_metrics",
           "plot_tracking", "plot_torques", "plot_errors", "run_demo", "DemoResult", "trajectory_from_config",
           "noise_from_config", "SlowRateWarning"]

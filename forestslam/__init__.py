"""forestslam: correct forest MLS trajectories with stems as Graph-SLAM landmarks."""

__version__ = "0.1.0"

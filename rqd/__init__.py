"""rqd: the onboard flight stack of the Roller-Quadrotor."""

__version__ = "0.1.0"

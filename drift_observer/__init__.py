"""drift_observer: steady-state Kalman drift observer for NOx model/sensor fusion.

The ROS-free core is :mod:`drift_observer.core.estimator`; :mod:`drift_observer.ros.node` is the
ROS 2 node, a thin adapter over it.
"""

__version__ = "0.3.0"

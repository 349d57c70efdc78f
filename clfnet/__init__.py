"""clfnet: learn a control Lyapunov function from stereo images to servo a UR5 to coloured cubes."""

__version__ = "0.1.0"

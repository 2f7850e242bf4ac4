"""npslam: object-level SLAM with a nonparametric pose graph (Mu et al., IROS 2016)."""

__version__ = "0.1.0"

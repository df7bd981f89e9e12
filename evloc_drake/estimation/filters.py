"""The fusion kernels, under the name their callers import (the code is in :mod:`.kernels`, a file per
family of algorithms)."""
from .kernels import (AckermannOdometry, CascadeEKF, CascadeModelsEKF, CascadeModelsKF, CascadeReducedEKF,
                      EncoderKF, EncoderOdometry, FilterKernel, FullEKF, FullUKF, InputAssignedEKF,
                      InputAssignedUKF, KernelBase, RobotModel, make_model, wrap_angle)

__all__ = ["FilterKernel", "KernelBase", "RobotModel", "make_model", "wrap_angle",
           "FullEKF", "FullUKF", "InputAssignedEKF", "InputAssignedUKF", "CascadeEKF",
           "CascadeReducedEKF", "CascadeModelsEKF", "CascadeModelsKF", "EncoderOdometry", "EncoderKF",
           "AckermannOdometry"]

"""bayesgrasp.distributions: priors on R^n, S^n and their products.

Every class is a ``torch.distributions.Distribution`` with batch/event shapes;
``sample(sample_shape, generator)`` (and ``rsample`` where reparameterised)
require a ``torch.Generator`` or an int seed. Arguments are validated here,
independently of torch's global validation flag.
"""

from bayesgrasp.distributions.mixtures import (
    AntipodalPowerSphericalMixture,
    seed_ch7_orientation_modes,
    seed_ch7_orientation_prior,
    seed_ch8_orientation_modes,
    seed_ch8_orientation_prior,
)
from bayesgrasp.distributions.power_spherical import PowerSpherical
from bayesgrasp.distributions.product import ProductDistribution
from bayesgrasp.distributions.uniform import UniformBox, UniformSphere, log_sphere_area
from bayesgrasp.distributions.von_mises_fisher import VonMisesFisher

__all__ = [
    "AntipodalPowerSphericalMixture",
    "PowerSpherical",
    "ProductDistribution",
    "UniformBox",
    "UniformSphere",
    "VonMisesFisher",
    "log_sphere_area",
    "seed_ch7_orientation_modes",
    "seed_ch7_orientation_prior",
    "seed_ch8_orientation_modes",
    "seed_ch8_orientation_prior",
]

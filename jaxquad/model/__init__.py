"""The vehicle: parameters, Newton-Euler dynamics, disturbances."""

"""The tracking-head tests build modules by registry name: register the plugin first."""

import lags  # noqa: F401  (registration)

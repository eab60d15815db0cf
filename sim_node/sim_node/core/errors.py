"""Exception root of sim_node."""


class SimError(ValueError):
    """Anything wrong with a simulator config, an action or an API call.

    It subclasses ValueError because every case is a bad value handed in by the caller; the
    message says what was wrong and what is allowed.
    """

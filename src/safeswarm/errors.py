"""The one error type a user sees: bad input, reported as one line and exit status 2."""


class SafeSwarmError(ValueError):
    """Invalid user input (a scenario field, a file, a policy name). The CLI prints it, exits 2."""

"""The project's error for a user's mistake: the CLI prints its message and exits with code 2."""


class UserInputError(Exception):
    """Bad input from a user (file, option, bundle); the message names what, the value, and the fix."""

"""The one exception type that reaches users."""


class KetoError(Exception):
    """A problem with the user's input (a bad tool spec, a malformed mesh, a bad count...).

    The message is one line naming the problem; the CLI prints it as ``keto: error: <message>``
    and exits with status 2, without a traceback.
    """

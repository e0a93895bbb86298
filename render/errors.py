"""The project's one exception type.

Every error a user can cause (bad file, bad field, bad option) is raised as
:class:`AvstimError` with a message that names the input, the problem and the fix.
The CLI turns it into a one-line message and exit code 2.
"""


class AvstimError(ValueError):
    """A user-facing error: the message names the file/field, the problem and the fix."""

    exit_code = 2

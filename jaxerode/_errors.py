"""The errors a user sees as one line: a bad scene (:class:`SceneError`), raised by the scene
loader and by the checks that run before any work (:mod:`jaxerode.timestep`'s fixed-step check)."""


class SceneError(ValueError):
    """A scene that cannot be read or is invalid; the message names the file, key path and value."""

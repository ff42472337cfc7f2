"""The exceptions the library raises for bad input; the CLI turns them into one line and an exit code.

Every message is about values, files and parameters, never about command-line
flags: the CLI maps an :class:`OptionError`'s ``option`` to its own flag.
"""

from __future__ import annotations


class BrdfError(ValueError):
    """Bad input or options: the message names the file, line, column or parameter.

    A message that suggests an option names it through ``{option}`` in
    ``template`` (the library shows ``option`` itself, e.g. ``radians=True``),
    so that the CLI can show its own flag instead (:meth:`named`).
    """

    def __init__(self, template: str, option: str | None = None, also: tuple[str, ...] = ()):
        self.option, self.template, self.also = option, template, tuple(also)
        templated = option is not None or bool(self.also)
        super().__init__(template.format(option=option, **{a: a for a in self.also}) if templated else template)

    def named(self, name: str, rename=None) -> str:
        """The message with the option called ``name`` (and each option of ``also``, written ``{max_memory}``
        in the template, called ``rename(it)``)."""
        if self.option is None and not self.also:
            return str(self)
        return self.template.format(option=name, **{a: (rename or str)(a) for a in self.also})


class DataError(BrdfError):
    """A sample file or sample set is malformed (the message names the file, line or column)."""


class FitFileError(BrdfError):
    """A fit file is missing, not valid JSON, or inconsistent with its model."""


class OptionError(BrdfError):
    """A function argument is outside its domain.

    ``option`` is the argument's name in the library (``starts``, ``max_memory``);
    ``template`` is the message with ``{option}`` where the option is named, so
    that the CLI can name its flag instead (``--starts``).
    """

    def __init__(self, option: str, template: str):
        super().__init__(template, option)


class ResourceError(BrdfError):
    """The work asked for would need more memory than the limit allows (nothing was allocated)."""

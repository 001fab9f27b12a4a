"""A command group that imports a command's module when the command is looked up, not when the app starts.

Typer builds a group's whole tree before it parses the command line: every command's module
imported and every parameter of every command resolved, for a call that runs one of them.
:func:`lazy_group` gives the app a group class whose commands are named up front, each by
where it is defined (``"module:attribute"``: a command function or a :class:`typer.Typer`
group), and built on first look-up, as typer would have built it: ``cmmi-bench info DATA``
imports and builds ``info`` alone, ``cmmi-bench --help`` every command, to list them.
"""

import importlib
from collections.abc import Callable, Iterator, Mapping, MutableMapping
from typing import TYPE_CHECKING, Any

import typer
import typer.main
from typer.core import TyperGroup

if TYPE_CHECKING:  # typer's own click (typer vendors it)
    from typer._click import Command, Context


def build_command(name: str, target: typer.Typer | Callable[..., Any]) -> "Command":
    """The click command typer builds for ``target`` registered as ``name`` in an app without shell completion.

    A :class:`typer.Typer` is its group (``app.add_typer(target, name=name)``); a function is the
    command of ``app.command(name)(target)``.
    """
    if isinstance(target, typer.Typer):
        group = typer.main.get_group(target)
        group.name = name
        return group
    single = typer.Typer(add_completion=False)
    single.command(name)(target)
    return typer.main.get_command(single)


class LazyCommands(MutableMapping[str, "Command"]):
    """A group's commands by name, each built by :func:`build_command` when it is first looked up.

    Examples
    --------
    >>> commands = LazyCommands({"info": "cmmi_bench.cli.dataset:info"})
    >>> list(commands), commands.built()
    (['info'], [])
    >>> commands["info"].name, commands.built()
    ('info', ['info'])
    """

    def __init__(self, where: Mapping[str, str]) -> None:
        self._where = dict(where)
        self._built: dict[str, Command] = {}

    def built(self) -> list[str]:
        """The names of the commands built so far."""
        return list(self._built)

    def __getitem__(self, name: str) -> "Command":
        if name not in self._built:
            module, _, attribute = self._where[name].partition(":")
            self._built[name] = build_command(name, getattr(importlib.import_module(module), attribute))
        return self._built[name]

    def __setitem__(self, name: str, command: "Command") -> None:
        self._built[name] = command

    def __contains__(self, name: object) -> bool:
        return name in self._where or name in self._built  # without building it

    def __delitem__(self, name: str) -> None:
        if name not in self:
            raise KeyError(name)
        self._where.pop(name, None)
        self._built.pop(name, None)

    def __iter__(self) -> Iterator[str]:
        return iter(dict.fromkeys([*self._where, *self._built]))

    def __len__(self) -> int:
        return len(dict.fromkeys([*self._where, *self._built]))


def lazy_group(where: Mapping[str, str]) -> type[TyperGroup]:
    """A :class:`~typer.core.TyperGroup` class (``typer.Typer(cls=...)``) whose commands are ``where``'s, in its order.

    ``where`` maps each command's name to ``"module:attribute"``; commands registered on the app with
    typer come after them.
    """

    class LazyGroup(TyperGroup):
        def __init__(self, **attrs: Any) -> None:
            super().__init__(**attrs)
            commands = LazyCommands(where)
            commands.update(self.commands)
            self.commands = commands

        def list_commands(self, ctx: "Context") -> list[str]:
            return list(self.commands)  # the names alone: typer's own builds every command to list them

    return LazyGroup

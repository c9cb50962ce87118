"""Building blocks of the official-checkpoint key mappings."""

from __future__ import annotations

import re
from collections.abc import Callable, Mapping, Sequence

from torch import Tensor

#: A rename rule: (regular expression matched against the whole official key, replacement) or
#: (pattern, callable(match, tensor) -> {our key: tensor}) for rules that reshape or split tensors.
RenameRule = tuple[str, str | Callable[[re.Match, Tensor], dict[str, Tensor]]]
#: A ``re`` group matching the entries of a BatchNorm (the released blocks and ours name them alike).
BN_ENTRIES = r'(weight|bias|running_mean|running_var|num_batches_tracked)'


class ReleasedKeyError(KeyError):
    """An official state dict does not fit the mapping (names the keys at fault)."""

    def __str__(self) -> str:  # KeyError quotes its message; print it plainly
        return str(self.args[0]) if self.args else ''


def rename_keys(
    state: Mapping[str, Tensor], rules: Sequence[RenameRule], *, block: str = ''
) -> dict[str, Tensor]:
    """Maps every key of ``state`` by the first rule whose pattern matches the whole key.

    Args:
        state: official keys (block prefix removed) -> tensors.
        rules: ``(pattern, replacement)``; a string replacement is a ``re`` template (``\\1``...),
            a callable returns the (possibly several, reshaped) entries of that key.
        block: the block's name, for the error message.

    Returns:
        dict[str, Tensor]: our keys -> tensors.

    Raises:
        ReleasedKeyError: a key no rule matches, or two keys mapped onto one of ours.
    """
    compiled = [(re.compile(pattern), repl) for pattern, repl in rules]
    out: dict[str, Tensor] = {}
    unmatched = []
    for key, value in state.items():
        for pattern, repl in compiled:
            match = pattern.fullmatch(key)
            if match is None:
                continue
            mapped = repl(match, value) if callable(repl) else {match.expand(repl): value}
            for new_key, new_value in mapped.items():
                if new_key in out:
                    raise ReleasedKeyError(
                        f'{block}: two official keys map onto {new_key!r} (the second: {key!r})'
                    )
                out[new_key] = new_value
            break
        else:
            unmatched.append(key)
    if unmatched:
        raise ReleasedKeyError(
            f'{block}: no mapping for official key(s) {unmatched[:20]} ({len(unmatched)} in all)'
        )
    return out


def split_in_proj(prefix: str, *, weight: str = 'in_proj_weight', bias: str = 'in_proj_bias'):
    """A rule callable splitting a packed ``in_proj_weight`` / ``in_proj_bias`` (q, k, v stacked on dim
    0, as ``nn.MultiheadAttention`` stores them) into ``{prefix}q_proj.weight`` ... ``v_proj.bias``.

    ``prefix`` is a ``re`` template expanded with the match (e.g. ``r'layers.\\1.self_attn.'``).
    """

    def _split(match: re.Match, value: Tensor) -> dict[str, Tensor]:
        if value.shape[0] % 3:
            raise ReleasedKeyError(
                f'{match.string}: packed q/k/v of {value.shape[0]} rows is not divisible by 3'
            )
        kind = 'weight' if match.string.endswith(weight) else 'bias'
        head = match.expand(prefix)
        q, k, v = value.chunk(3, dim=0)
        return {f'{head}{name}_proj.{kind}': part.clone() for name, part in zip('qkv', (q, k, v))}

    return _split

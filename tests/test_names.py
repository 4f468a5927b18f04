"""Names can never change an answer: every symbol derive generates is out of a model's reach.

Generated symbols: the input derivatives ``<u>_d<j>`` (``--input-derivatives``; the chains
of unknown inputs ``<w>_d<j>``) and the rank-loss helpers ``__g<k>``, ``__sin_<s>``,
``__cos_<s>``. A model declaring one of them is refused in one line, by both methods and
whatever the options; the same model with the name changed gets its answer.
"""

from __future__ import annotations

import pytest

from obsanalysis.cli import main
from obsanalysis.errors import InputError
from obsanalysis.models.modelfile import load_toml
from obsanalysis.symbolic.derivation import derive

# a state named like the derivative of the input u: the symbolic method once merged the two
# and called it observable
CLASH = """name = "clash"
states = ["x", "{name}"]
inputs = ["u"]
[dynamics]
x = "u*{name}"
{name} = "0"
[outputs]
y = "x"
"""


def _file(tmp_path, text, stem="m"):
    f = tmp_path / f"{stem}.toml"
    f.write_text(text)
    return f


@pytest.mark.parametrize("name", ["u_d1", "u_d2", "u_d12"])
@pytest.mark.parametrize("method", ["symbolic", "numeric"])
@pytest.mark.parametrize("varying", [False, True])
def test_a_state_named_like_an_input_derivative_is_refused(tmp_path, name, method, varying):
    m = load_toml(_file(tmp_path, CLASH.format(name=name)))
    with pytest.raises(InputError, match=f"'{name}' is reserved.*input 'u'"):
        derive(m, order=2, method=method, input_derivatives=varying)


def test_the_renamed_model_gets_the_same_answer_by_both_methods(tmp_path):
    m = load_toml(_file(tmp_path, CLASH.format(name="v")))
    for method in ("symbolic", "numeric"):
        d = derive(m, order=2, method=method, input_derivatives=True)
        assert d.structure.observable == {"x": True, "v": True}, method


def test_a_parameter_or_an_input_named_like_an_input_derivative_is_refused(tmp_path):
    par = ('name = "p"\nstates = ["x"]\ninputs = ["u"]\n[parameters]\nu_d1 = 2\n'
           '[dynamics]\nx = "u_d1*u"\n[outputs]\ny = "x"\n')
    inp = ('name = "i"\nstates = ["x"]\ninputs = ["u", "u_d1"]\n'
           '[dynamics]\nx = "u + u_d1"\n[outputs]\ny = "x"\n')
    for text in (par, inp):
        with pytest.raises(InputError, match="'u_d1' is reserved"):
            derive(load_toml(_file(tmp_path, text)))


def test_a_state_named_like_an_unknown_input_derivative_is_refused(tmp_path):
    text = ('name = "w"\nstates = ["x", "w_d1"]\nunknown_inputs = ["w"]\n'
            '[dynamics]\nx = "w + w_d1"\nw_d1 = "0"\n[outputs]\ny = "x"\n')
    with pytest.raises(InputError, match="'w_d1' is reserved.*input 'w'"):
        derive(load_toml(_file(tmp_path, text)))


@pytest.mark.parametrize("name", ["__g0", "__g3", "__sin_x", "__cos_x", "__anything"])
def test_names_of_the_internal_helpers_are_refused(tmp_path, name):
    text = (f'name = "h"\nstates = ["x", "{name}"]\n[dynamics]\nx = "sin(x)*{name}"\n'
            f'{name} = "cos(x)"\n[outputs]\ny = "x**2 + {name}"\n')
    m = load_toml(_file(tmp_path, text))
    for method in ("symbolic", "numeric"):
        with pytest.raises(InputError, match=f"'{name}' is reserved.*helper"):
            derive(m, method=method)


def test_the_cli_refuses_in_one_line(tmp_path, capsys):
    f = _file(tmp_path, CLASH.format(name="u_d1"))
    assert main(["derive", str(f), "--input-derivatives"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "reserved" in err


def test_names_that_only_look_alike_are_accepted(tmp_path):
    """``u_d1`` is reserved only where u is an input; ``x_d1`` of a state, ``ud1``, ``_g0``
    are ordinary names."""
    text = ('name = "ok"\nstates = ["x", "x_d1", "ud1", "_g0"]\ninputs = ["u"]\n'
            '[dynamics]\nx = "x_d1 + u"\nx_d1 = "ud1"\nud1 = "_g0"\n_g0 = "0"\n'
            '[outputs]\ny = "x"\n')
    d = derive(load_toml(_file(tmp_path, text)), order="auto")
    assert d.structure.rank == 4

"""parse_key: the one resolver of scenario keys (batch grid keys, study keys)."""

from par4.simulation.scenario import parse_key


def test_the_forms_of_a_key():
    k = parse_key("controllers.apd.kp[2]")
    assert (k.base, k.index, k.table, k.name, k.label, k.bare) == ("controllers.apd.kp", 2, "controller", "kp", "apd",
                                                                   False)
    assert k.unlabelled == k.canonical == "controller.kp"
    assert parse_key("controller") [2:5] == (None, "controller", "")
    d = parse_key("duration")
    assert (d.table, d.name, d.bare, d.canonical) == ("simulation", "duration", True, "simulation.duration")
    s = parse_key("simulation.start[0]")
    assert (s.base, s.index, s.table, s.name, s.canonical) == ("simulation.start", 0, "simulation", "start",
                                                               "simulation.start")
    assert parse_key("simulation.start[0]", elements=False).name == "start[0]"
    assert parse_key("foo.bar").table is None and parse_key("robot").name == ""

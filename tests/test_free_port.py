"""The tests' port helper: a port handed out once is never handed out again, so the ports of
one Ray node (or of two servers in one test) cannot collide."""

from tests.pg import free_port


def test_free_port_never_repeats_a_port():
    # The kernel's bind(0) gives a just-closed port again often: about one draw in ten
    # repeats among 3,000.
    ports = [free_port() for _ in range(3000)]
    assert len(set(ports)) == len(ports)

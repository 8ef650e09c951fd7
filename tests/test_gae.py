"""GAE and returns against a hand computation, with a termination and a time-limit truncation."""

import torch

from mtnerve.ppo.gae import compute_gae


def test_gae_matches_hand_computation_with_termination_and_truncation():
    g, lam = 0.9, 0.8
    # One env, 5 steps: the episode terminates after step 1, is truncated after step 3, then runs on.
    r = torch.tensor([1.0, 2.0, 3.0, 4.0, 5.0])
    v = torch.tensor([0.5, 0.4, 0.3, 0.2, 0.1])
    term = torch.tensor([False, True, False, False, False])
    trunc = torch.tensor([False, False, False, True, False])
    final_v = torch.tensor([0.0, 99.0, 0.0, 0.7, 0.0])  # V(final obs) of the truncated step (99: must be ignored)
    last_v = torch.tensor([0.6])

    adv, ret = compute_gae(r[:, None], v[:, None], term[:, None], trunc[:, None], final_v[:, None], last_v, g, lam)

    # Hand computation, step by step from the end.
    d4 = 5.0 + g * 0.6 - 0.1  # continues into the next rollout: bootstrap with last value
    a4 = d4
    d3 = 4.0 + g * 0.7 - 0.2  # truncated: bootstrap with V(final obs), do not carry a4 back
    a3 = d3
    d2 = 3.0 + g * 0.2 - 0.3
    a2 = d2 + g * lam * a3
    d1 = 2.0 - 0.4  # terminated: no bootstrap
    a1 = d1
    d0 = 1.0 + g * 0.4 - 0.5
    a0 = d0 + g * lam * a1
    expected = torch.tensor([a0, a1, a2, a3, a4])
    torch.testing.assert_close(adv[:, 0], expected)
    torch.testing.assert_close(ret[:, 0], expected + v)


def test_gae_with_lambda_one_and_no_ends_is_the_discounted_return():
    g = 0.99
    r = torch.rand(6, 3)
    v = torch.rand(6, 3)
    last_v = torch.rand(3)
    no = torch.zeros(6, 3, dtype=torch.bool)
    _, ret = compute_gae(r, v, no, no, torch.zeros(6, 3), last_v, g, 1.0)
    expected = torch.zeros(6, 3)
    acc = last_v.clone()
    for t in range(5, -1, -1):
        acc = r[t] + g * acc
        expected[t] = acc
    torch.testing.assert_close(ret, expected)


def test_gae_columns_are_independent_environments():
    g, lam = 0.99, 0.95
    r, v = torch.rand(8, 4), torch.rand(8, 4)
    term = torch.rand(8, 4) < 0.2
    trunc = (torch.rand(8, 4) < 0.2) & ~term
    fv, lv = torch.rand(8, 4), torch.rand(4)
    adv, _ = compute_gae(r, v, term, trunc, fv, lv, g, lam)
    for e in range(4):
        one, _ = compute_gae(
            r[:, e : e + 1],
            v[:, e : e + 1],
            term[:, e : e + 1],
            trunc[:, e : e + 1],
            fv[:, e : e + 1],
            lv[e : e + 1],
            g,
            lam,
        )
        torch.testing.assert_close(adv[:, e], one[:, 0])

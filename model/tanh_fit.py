"""The coefficients of `tanh_scalar` in `src/kernels.rs`: tanh(x) ≈ x·P(x²)/Q(x²) on [0, 9],
P of degree 6, Q of degree 3 with Q(0) = 1, fitted for the smallest largest absolute error.

Each round solves the linearised least-squares problem x·P(t) − tanh(x)·Q(t) = 0 at Chebyshev
points, divided by the last round's Q (so it converges to the true rational fit), and raises
the weight of the points with the largest error (Lawson's rule, towards the minimax fit).
Needs mpmath; prints the largest error every five rounds, then the coefficients rounded to
f32, highest power first, as the Rust code lists them.

    python3 model/tanh_fit.py
"""
import struct

import mpmath as mp

mp.mp.dps = 40
P_DEGREE, Q_DEGREE, UPPER, POINTS, ROUNDS = 6, 3, mp.mpf(9), 600, 40

xs = [UPPER * (1 - mp.cos(mp.pi * (i + 0.5) / POINTS)) / 2 for i in range(POINTS)]
xs = [x for x in xs if x > mp.mpf("1e-4")]
ys = [mp.tanh(x) for x in xs]


def fit(weights, last_q):
    rows, rhs = [], []
    for x, y, w, q in zip(xs, ys, weights, last_q):
        t, scale = x * x, mp.sqrt(w) / q
        rows.append([x * t**j * scale for j in range(P_DEGREE + 1)]
                    + [-y * t**j * scale for j in range(1, Q_DEGREE + 1)])
        rhs.append(y * scale)
    a, b = mp.matrix(rows), mp.matrix(rhs)
    c = mp.lu_solve(a.T * a, a.T * b)
    return ([c[j] for j in range(P_DEGREE + 1)],
            [mp.mpf(1)] + [c[P_DEGREE + 1 + j] for j in range(Q_DEGREE)])


def poly(coefficients, t):
    return mp.polyval(coefficients[::-1], t)


weights, last_q = [mp.mpf(1)] * len(xs), [mp.mpf(1)] * len(xs)
for round_ in range(ROUNDS):
    p, q = fit(weights, last_q)
    last_q = [poly(q, x * x) for x in xs]
    errors = [abs(x * poly(p, x * x) / poly(q, x * x) - y) for x, y in zip(xs, ys)]
    worst = max(errors)
    weights = [w * (e / worst) ** mp.mpf("0.7") + mp.mpf("1e-30") for w, e in zip(weights, errors)]
    total = sum(weights)
    weights = [w / total * len(weights) for w in weights]
    if round_ % 5 == 4:
        print(f"round {round_ + 1}: largest error {mp.nstr(worst, 5)}")


def f32(v):
    """The shortest decimal that rounds to v's nearest f32."""
    x = struct.unpack("f", struct.pack("f", float(v)))[0]
    return next(s for d in range(1, 12) if struct.unpack("f", struct.pack("f", float(s := "%.*e" % (d, x))))[0] == x)


print("P:", ", ".join(f32(c) for c in reversed(p)))
print("Q:", ", ".join(f32(c) for c in reversed(q)))

#!/usr/bin/env python3
"""Reference traces for tests/gp_minimize.rs: minimize.m (C. E. Rasmussen, GPML, 2006-09-08),
written out again in plain Python (no numpy) with a negative `length` (a budget in function
evaluations) and red = 1, run on Rosenbrock functions. Prints the fixture JSON on stdout:

    cd gp && python3 scripts/minimize_reference.py > tests/fixtures/minimize_reference.json

Each case records every evaluated f in order, the final X and the evaluation count, so the Rust
port can be compared step by step.
"""
import json
import math

INT, EXT, MAX, RATIO, SIG = 0.1, 3.0, 20, 10.0, 0.1
RHO = SIG / 2
REALMIN = 2.2250738585072014e-308


def dot(a, b):
    s = 0.0
    for x, y in zip(a, b):
        s += x * y
    return s


def axpy(x, t, s):
    return [xi + t * si for xi, si in zip(x, s)]


def minimize(f, X, length):
    """minimize.m with length < 0; f returns (value, gradient) or raises."""
    assert length < 0
    i = 0
    ls_failed = False
    f0, df0 = f(X)
    i += 1
    s = [-g for g in df0]
    d0 = -dot(s, s)
    x3 = 1.0 / (1.0 - d0)
    while i < abs(length):
        X0, F0, dF0 = X, f0, df0
        M = min(MAX, -length - i)
        while True:
            x2, f2, d2, f3, df3 = 0.0, f0, d0, f0, df0
            success = False
            while not success and M > 0:
                try:
                    M -= 1
                    i += 1
                    f3, df3 = f(axpy(X, x3, s))
                    if not math.isfinite(f3) or not all(math.isfinite(g) for g in df3):
                        raise ValueError
                    success = True
                except (ValueError, ArithmeticError):
                    x3 = (x2 + x3) / 2
            if f3 < F0:
                X0, F0, dF0 = axpy(X, x3, s), f3, df3
            d3 = dot(df3, s)
            if d3 > SIG * d0 or f3 > f0 + x3 * RHO * d0 or M == 0:
                break
            x1, f1, d1 = x2, f2, d2
            x2, f2, d2 = x3, f3, d3
            A = 6 * (f1 - f2) + 3 * (d2 + d1) * (x2 - x1)
            B = 3 * (f2 - f1) - (2 * d1 + d2) * (x2 - x1)
            disc = B * B - A * d1 * (x2 - x1)
            x3 = float("nan") if disc < 0 else x1 - d1 * (x2 - x1) ** 2 / (B + math.sqrt(disc))
            if math.isnan(x3) or math.isinf(x3) or x3 < 0:
                x3 = x2 * EXT
            elif x3 > x2 * EXT:
                x3 = x2 * EXT
            elif x3 < x2 + INT * (x2 - x1):
                x3 = x2 + INT * (x2 - x1)
        while (abs(d3) > -SIG * d0 or f3 > f0 + x3 * RHO * d0) and M > 0:
            if d3 > 0 or f3 > f0 + x3 * RHO * d0:
                x4, f4, d4 = x3, f3, d3
            else:
                x2, f2, d2 = x3, f3, d3
            if f4 > f0:
                x3 = x2 - (0.5 * d2 * (x4 - x2) ** 2) / (f4 - f2 - d2 * (x4 - x2))
            else:
                A = 6 * (f2 - f4) / (x4 - x2) + 3 * (d4 + d2)
                B = 3 * (f4 - f2) - (2 * d2 + d4) * (x4 - x2)
                disc = B * B - A * d2 * (x4 - x2) ** 2
                x3 = float("nan") if disc < 0 or A == 0 else x2 + (math.sqrt(disc) - B) / A
            if math.isnan(x3) or math.isinf(x3):
                x3 = (x2 + x4) / 2
            x3 = max(min(x3, x4 - INT * (x4 - x2)), x2 + INT * (x4 - x2))
            f3, df3 = f(axpy(X, x3, s))
            if f3 < F0:
                X0, F0, dF0 = axpy(X, x3, s), f3, df3
            M -= 1
            i += 1
            d3 = dot(df3, s)
        if abs(d3) < -SIG * d0 and f3 < f0 + x3 * RHO * d0:
            X = axpy(X, x3, s)
            f0 = f3
            beta = (dot(df3, df3) - dot(df0, df3)) / dot(df0, df0)
            s = [beta * si - g for si, g in zip(s, df3)]
            df0 = df3
            d3 = d0
            d0 = dot(df0, s)
            if d0 > 0:
                s = [-g for g in df0]
                d0 = -dot(s, s)
            x3 = x3 * min(RATIO, d3 / (d0 - REALMIN))
            ls_failed = False
        else:
            X, f0, df0 = X0, F0, dF0
            if ls_failed or i > abs(length):
                break
            s = [-g for g in df0]
            d0 = -dot(s, s)
            x3 = 1.0 / (1.0 - d0)
            ls_failed = True
    return X, f0, i


def rosenbrock(x):
    """sum_k 100 (x_{k+1} - x_k^2)^2 + (1 - x_k)^2, same operation order as the Rust test."""
    f = 0.0
    g = [0.0] * len(x)
    for k in range(len(x) - 1):
        a = x[k + 1] - x[k] * x[k]
        b = 1.0 - x[k]
        f += 100.0 * a * a + b * b
        g[k] += -400.0 * x[k] * a - 2.0 * b
        g[k + 1] += 200.0 * a
    return f, g


def traced(fun, trace):
    def f(x):
        v, g = fun(x)
        trace.append(v)
        return v, g
    return f


def case(name, x0, budget):
    trace = []
    X, f0, i = minimize(traced(rosenbrock, trace), list(x0), -budget)
    return {"name": name, "x0": list(x0), "max_evals": budget, "trace": trace,
            "x": X, "f": f0, "evals": i}


if __name__ == "__main__":
    cases = [
        case("rosenbrock2d", [-1.0, 0.0], 60),
        case("rosenbrock5d", [-1.2, 1.0, -0.5, 0.3, 0.8], 80),
    ]
    print(json.dumps({"source": "scripts/minimize_reference.py", "cases": cases}, indent=1))

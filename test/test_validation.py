"""The shared argument checks: every failure is a ValidationError naming the argument."""

from __future__ import annotations

import math

import numpy as np
import pytest

from wiener_mapping.errors import ValidationError
from wiener_mapping.validation import (as_choice, as_covariance_values, as_int, as_real,
                                       as_string, check_interval)


@pytest.mark.parametrize(('kwargs', 'value', 'match'), [
    ({}, 'x', r"^v: expected a number, got 'x'$"),
    ({}, True, r'^v: expected a number, got True$'),
    ({}, math.nan, r'^v: expected a finite number, got nan$'),
    ({'minimum': 0.0, 'unit': 'm'}, -1.0, r'^v: expected a finite non-negative number in m, '),
    ({'minimum': 0.0, 'open_minimum': True}, 0.0, r'^v: expected a finite positive number, '),
    ({'minimum': 0.0, 'maximum': 1.0, 'open_maximum': True}, 1.0,
     r'^v: expected a finite number in \[0, 1\), got 1.0$'),
    ({'maximum': 2}, 3.0, r'^v: expected a finite number in \(-inf, 2\], got 3.0$'),
])
def test_as_real_rejects_with_the_argument_name(kwargs: dict, value: object, match: str) -> None:
    with pytest.raises(ValidationError, match=match):
        as_real(value, 'v', **kwargs)


def test_as_real_accepts_numbers_in_range() -> None:
    assert as_real(np.float32(0.5), 'v', minimum=0.0, maximum=1.0) == 0.5
    assert as_real(2, 'v', minimum=2) == 2.0
    assert as_real('1.5', 'v') == 1.5          # as float() reads it


@pytest.mark.parametrize(('value', 'args', 'match'), [
    (2.0, (), r'^n: expected an integer, got 2.0$'),
    (True, (), r'^n: expected an integer, got True$'),
    (0, (1,), r'^n: expected an integer >= 1, got 0$'),
    (9, (None, 8), r'^n: expected an integer <= 8, got 9$'),
    (9, (1, 8), r'^n: expected an integer in \[1, 8\], got 9$'),
])
def test_as_int_is_strict(value: object, args: tuple, match: str) -> None:
    with pytest.raises(ValidationError, match=match):
        as_int(value, 'n', *args)


def test_as_int_accepts_numpy_integers() -> None:
    out = as_int(np.int64(3), 'n', 1)
    assert out == 3 and type(out) is int


def test_choice_string_and_interval() -> None:
    assert as_choice('a', 'c', ('a', 'b')) == 'a'
    with pytest.raises(ValidationError, match=r"^c: expected one of a, b, got 'x'$"):
        as_choice('x', 'c', ('a', 'b'))
    with pytest.raises(ValidationError, match=r'^s: expected a string, got 3$'):
        as_string(3, 's')
    check_interval(1, 'q', 1, 100000)
    with pytest.raises(ValidationError,
                       match=r'^q: 0 is outside \[1, 100000\] messages \(history depth\)$'):
        check_interval(0, 'q', 1, 100000, unit='messages', meaning='history depth')
    with pytest.raises(ValidationError, match=r'^r: 2500000.0 is outside \[0, 1e\+06\]$'):
        check_interval(2.5e6, 'r', 0.0, 1e6)


@pytest.mark.parametrize(('value', 'expected'), [
    (0.5, 0.5 * np.eye(2)), ([0.5], 0.5 * np.eye(2)), ([1.0, 2.0], np.diag([1.0, 2.0])),
    ([1.0, 0.1, 0.1, 2.0], [[1.0, 0.1], [0.1, 2.0]]), ([[1.0, 0.0], [0.0, 3.0]], np.diag([1.0, 3.0]))])
def test_covariance_values_forms(value: object, expected: object) -> None:
    np.testing.assert_array_equal(as_covariance_values(value, 'q'), expected)


def test_covariance_values_errors() -> None:
    with pytest.raises(ValidationError, match=r'^q: expected 1 value \(isotropic\), 2 '):
        as_covariance_values([1.0, 2.0, 3.0], 'q')
    with pytest.raises(ValidationError, match='q: covariance is not positive definite'):
        as_covariance_values([0.0], 'q')
    np.testing.assert_array_equal(as_covariance_values([0.0], 'q', allow_singular=True),
                                  np.zeros((2, 2)))

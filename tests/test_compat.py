"""ampo_jax.compat gives the same behaviour on whichever jax of the tested range is installed."""

import inspect
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.sharding import AxisType, NamedSharding
from jax.sharding import PartitionSpec as P

from ampo_jax import compat


def test_make_mesh_equals_jax_make_mesh_called_by_position():
    got, want = compat.make_mesh((1,), ("x",)), jax.make_mesh((1,), ("x",))
    assert got.axis_names == want.axis_names == ("x",)
    assert dict(got.shape) == dict(want.shape) == {"x": 1}
    assert got.axis_types == want.axis_types
    assert list(got.devices.flat) == list(want.devices.flat) == jax.devices()[:1]


def test_make_mesh_passes_axis_types_and_devices_through():
    mesh = compat.make_mesh([1, 1], ["a", "b"], axis_types=(AxisType.Auto, AxisType.Explicit),
                            devices=jax.devices()[:1])
    assert mesh.axis_types == (AxisType.Auto, AxisType.Explicit)
    assert mesh.devices.shape == (1, 1)


def test_make_mesh_refuses_sizes_that_do_not_match_the_devices():
    with pytest.raises(ValueError):
        compat.make_mesh((len(jax.devices()) + 1,), ("x",))


def test_jax_make_mesh_first_parameter_is_one_of_the_two_names_the_shim_bridges():
    first = next(iter(inspect.signature(jax.make_mesh).parameters))
    assert first in ("axis_shapes", "axis_sizes")


def test_shard_map_keeps_the_signature_and_behaviour_used_here():
    params = inspect.signature(jax.shard_map).parameters
    assert {"mesh", "in_specs", "out_specs", "check_vma"} <= set(params)
    assert all(params[p].kind is inspect.Parameter.KEYWORD_ONLY for p in ("mesh", "in_specs", "out_specs", "check_vma"))
    mesh = compat.make_mesh((1,), ("x",))
    x = jax.device_put(jnp.arange(4.0), NamedSharding(mesh, P("x")))
    doubled = jax.shard_map(lambda a: 2 * a, mesh=mesh, in_specs=P("x"), out_specs=P("x"), check_vma=False)
    summed = jax.shard_map(lambda a: jax.lax.psum(a, "x"), mesh=mesh, in_specs=P("x"), out_specs=P(), check_vma=True)
    np.testing.assert_array_equal(np.asarray(jax.jit(doubled)(x)), [0.0, 2.0, 4.0, 6.0])
    np.testing.assert_array_equal(np.asarray(summed(x)), [0.0, 1.0, 2.0, 3.0])


def test_single_device_sharding_equals_the_class_jax_0_12_deprecates_and_warns_not():
    device = jax.devices()[0]
    with warnings.catch_warnings():
        warnings.simplefilter("error", DeprecationWarning)
        got = compat.single_device_sharding(device)
    assert got.device_set == {device} and got.is_fully_replicated
    x = jax.device_put(jnp.arange(6.0).reshape(2, 3), got)
    assert x.sharding.device_set == {device}
    np.testing.assert_array_equal(np.asarray(x), np.arange(6.0).reshape(2, 3))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        assert got == jax.sharding.SingleDeviceSharding(device)

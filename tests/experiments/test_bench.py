"""experiments/bench.py: its subcommands run end to end on CPU (--smoke: tiny sizes) and print reports."""

import os
import subprocess
import sys

import pytest

pytestmark = pytest.mark.children_compile_fast  # tests/conftest.py: their children at LLVM level 0

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def test_envs_smoke(tmp_path):
    out = tmp_path / "bench.md"
    result = subprocess.run(
        [sys.executable, "experiments/bench.py", "envs", "--smoke", "--out", str(out)],
        cwd=REPO,
        env={**os.environ, "JAX_PLATFORMS": "cpu"},
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    table = out.read_text()
    for name in ("navigation", "reference"):
        assert f"| {name} | mpe2 python | 1 |" in table
        assert f"| {name} | jax cpu | 2 |" in table
    assert "jax 0." in table and "command: `python experiments/bench.py envs --smoke --out" in table


@pytest.mark.slow
def test_time_smoke():
    """Sections 1 (iterations), 4 (memory) and 5 (4 seeds sharded over 2 forced CPU devices) end to end."""
    cmd = [sys.executable, "experiments/bench.py", "time", "--smoke", "--algos", "cpig"]
    cmd += ["--sections", "1,4,5", "--scale-devices", "2"]
    env = {
        **os.environ,
        "JAX_PLATFORMS": "cpu",
        "PYTHONPATH": REPO,
        "XLA_FLAGS": f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=2",
    }
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, env=env, timeout=900)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "| navigation | cpig | - | 1 |" in proc.stdout  # several seeds: section 5 (4 seeds)
    assert "memory halfcheetah_6x1 x 2 seeds: replay buffer" in proc.stdout
    assert "memory humanoid_17x1 x 2 seeds" in proc.stdout
    assert "| navigation | 2 | 4 |" in proc.stdout, proc.stdout[-2000:]


def test_time_rejects_a_bad_solver_setting_before_compiling():
    cmd = [sys.executable, "experiments/bench.py", "time", "--smoke", "--solvers", "default,fast"]
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "PYTHONPATH": REPO}
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode != 0 and "solver 'fast'" in proc.stderr


def test_iteration_config_carries_the_solver_and_denoising_steps():
    sys.path.insert(0, REPO)
    from experiments.bench import iteration_config, parse_solver

    assert parse_solver("default") == ()
    assert parse_solver("4x2") == (("ls_iterations", 2), ("solver_iterations", 4))
    with pytest.raises(ValueError, match="solver 'fast'"):
        parse_solver("fast")
    config = iteration_config("halfcheetah_2x3", "cpig_dm", "4x2", 20, iters=50, smoke=True)
    assert dict(config.env_options) == {"solver_iterations": 4, "ls_iterations": 2, "episode_length": 20}
    assert config.diffusion_steps == 20 and config.batch_size == 16 and config.eval_every == 50
    nav = iteration_config("navigation", "cpig", "default", None, iters=50, smoke=False)
    assert nav.env_options == () and nav.batch_size == 256 and nav.warmup_steps == 256


def test_update_census_overrides_reach_the_algorithms_that_have_the_key():
    sys.path.insert(0, REPO)
    from experiments.bench import parse_set, update_config

    overrides = parse_set(["critic_layer_norm=true", "batch_size=64"])
    assert overrides == {"critic_layer_norm": True, "batch_size": 64}
    cpig = update_config("navigation", "cpig", overrides)
    assert cpig.critic_layer_norm is True and cpig.batch_size == 64
    assert update_config("navigation", "cpig").critic_layer_norm is False
    hatd3 = update_config("navigation", "hatd3", overrides)  # no such setting: left out, not refused
    assert hatd3.batch_size == 64
    with pytest.raises(AttributeError, match="'critic_layer_norm' is a setting of cpig"):
        _ = hatd3.critic_layer_norm
    with pytest.raises(SystemExit, match="unknown config key 'critic_layer_nrm'"):
        parse_set(["critic_layer_nrm=true"])


def test_a_set_value_out_of_range_is_one_usage_error_naming_it(capsys):
    from experiments import bench

    with pytest.raises(SystemExit) as exit_:
        bench.main(["train", "--smoke", "--env", "navigation", "--algos", "cpig", "--seeds", "1",
                    "--updates-per-step", "2", "--set", "update_unroll=3"])  # fmt: skip
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert "bench.py train: error: update_unroll=3: must divide updates_per_step=2 (allowed: 0, 1, 2" in err
    assert "Traceback" not in err


def test_every_subcommand_has_help():
    sys.path.insert(0, REPO)
    from experiments import bench

    names = ("envs", "envs-mjx", "init", "time", "train", "census-chunk", "census-update")
    for name in names:
        with pytest.raises(SystemExit) as exit_:
            bench.main([name, "--help"])
        assert exit_.value.code == 0


def test_censuses_refuse_on_policy_algorithms_before_compiling():
    from experiments import bench

    for sub in ("census-update", "census-chunk"):
        with pytest.raises(SystemExit, match=r"--algos mappo,mat: on-policy .*allowed: cpig, "):
            bench.main([sub, "--envs", "navigation", "--algos", "hatd3,mappo,mat", "--seeds", "1"])


def test_censuses_lower_threefry_as_the_gpu_does_same_numbers_and_restore_the_cpu_rule():
    """JAX's CPU lowering of threefry is a rolled loop per draw; the censuses count the GPU's unrolled form,
    which draws the same numbers; outside the block the CPU rule is back."""
    import jax
    import numpy as np

    from experiments import bench

    key = jax.random.key(3)

    def draw(k):  # a split and two draws: three threefry calls
        a, b = jax.random.split(k)
        return jax.random.normal(a, (4, 3)), jax.random.uniform(b, (5,))

    def lowered(fn):  # StableHLO: XLA may unroll a small program's loops itself when it compiles
        return jax.jit(fn).lower(key)

    with bench.threefry_lowering("gpu"):
        gpu = lowered(lambda k: draw(k))
    cpu = lowered(lambda k: draw(k))
    with bench.threefry_lowering("cpu"):
        cpu_again = lowered(lambda k: draw(k))
    assert gpu.as_text().count("stablehlo.while") == 0
    assert cpu.as_text().count("stablehlo.while") == cpu_again.as_text().count("stablehlo.while") == 3
    for ours, theirs in zip(gpu.compile()(key), cpu.compile()(key), strict=True):
        np.testing.assert_array_equal(ours, theirs)


def test_count_ops_finds_ops_whose_result_type_is_a_long_tuple():
    """A loop's tuple type with more than five elements prints `/*index=5*/` comments (with `=`)."""
    from experiments import bench

    hlo = """ENTRY %main.1 (p: f32[2]) -> f32[2] {
  %fusion.1 = f32[2]{0} fusion(%p), kind=kLoop, calls=%fused_computation
  %while.7 = (s32[], f32[2]{0}, f32[2]{0}, f32[2]{0}, f32[2]{0}, /*index=5*/f32[2]{0}) while(%t), body=%b
  %dot.2 = f32[2,2]{1,0} dot(%a, %b), lhs_contracting_dims={1}, rhs_contracting_dims={0}
  ROOT %fusion.2 = (f32[2]{0}, f32[2]{0}) fusion(%dot.2, %while.7), kind=kLoop, calls=%fused_computation.1
}"""
    counts = bench.count_ops(hlo)
    assert (counts["fusion"], counts["while"], counts["dot"], counts["gather"]) == (2, 1, 1, 0)


def test_count_ops_counts_a_matmul_inside_a_fusion_once():
    """The CPU fuses a matmul with its bias add: one launch, the fusion's. Only the entry's own dot is a
    second matmul launch; a gather counts wherever it is, its fusion's body included."""
    from experiments import bench

    hlo = """%fused_computation (p0: f32[2,2], p1: f32[2,2], p2: f32[2]) -> f32[2,2] {
  %p0 = f32[2,2]{1,0} parameter(0)
  %p1 = f32[2,2]{1,0} parameter(1)
  %dot.1 = f32[2,2]{1,0} dot(%p0, %p1), lhs_contracting_dims={1}, rhs_contracting_dims={0}
  %gather.1 = f32[2]{0} gather(%p2, %i), offset_dims={}, slice_sizes={1}
  ROOT %add.1 = f32[2,2]{1,0} add(%dot.1, %b)
}

ENTRY %main.2 (a: f32[2,2], b: f32[2,2]) -> f32[2,2] {
  %a = f32[2,2]{1,0} parameter(0)
  %b = f32[2,2]{1,0} parameter(1)
  %fusion.1 = f32[2,2]{1,0} fusion(%a, %b), kind=kOutput, calls=%fused_computation
  ROOT %dot.2 = f32[2,2]{1,0} dot(%fusion.1, %b), lhs_contracting_dims={1}, rhs_contracting_dims={0}
}"""
    counts = bench.count_ops(hlo)
    assert (counts["fusion"], counts["dot"], counts["gather"], counts["while"]) == (1, 1, 1, 0)


def test_census_chunk_derived_rows_follow_the_update_loops_unroll():
    """Hand-made part counts of an iteration of 10 updates: rolled, outside = iteration - update and per
    iteration = outside + 10 x update; all ten unrolled (XLA fuses across their boundaries, so nothing is
    subtracted: the iteration holds 10 x 7 fusions less 6 merged), the iteration's own counts and no outside
    row; partly unrolled, neither (the loop table has those launches)."""
    from experiments import bench

    def counts(fusion, dot):
        return {"fusion": fusion, "dot": dot, "custom-call": 0, "while": 0, "gather": 1, "critical path": 9}

    rolled = {"update": counts(7, 2), "iteration": counts(12, 3)}
    (outside, per_iteration) = bench.derived_parts(rolled, 10, 1)
    assert outside == ("outside update", {"fusion": 5, "dot": 1, "custom-call": 0, "while": 0, "gather": 0})
    assert per_iteration[0] == "per iteration (10 updates)"
    assert per_iteration[1] == {"fusion": 75, "dot": 21, "custom-call": 0, "while": 0, "gather": 10}
    unrolled = {"update": counts(7, 2), "iteration": counts(69, 21)}
    (_, outside), (_, per_iteration) = bench.derived_parts(unrolled, 10, 10)
    assert set(outside.values()) == {"-"} and "critical path" not in per_iteration
    assert per_iteration == {"fusion": 69, "dot": 21, "custom-call": 0, "while": 0, "gather": 1}
    (_, outside), (_, per_iteration) = bench.derived_parts(unrolled, 10, 5)
    assert set(outside.values()) == set(per_iteration.values()) == {"-"}
    # update_metrics=last, rolled: the loop's body is the metric-free update (5 fusions, 2 dots), the
    # full update (7, 2) runs once after the loop, inside the iteration's program (12 + 7 + 5 = 24)
    last = {"update": counts(7, 2), "update, no metrics": counts(5, 2), "iteration": counts(24, 5)}
    (_, outside), (_, per_iteration) = bench.derived_parts(last, 10, 1, "last")
    assert (outside["fusion"], outside["dot"]) == (12, 1)
    assert (per_iteration["fusion"], per_iteration["dot"]) == (12 + 9 * 5 + 7, 1 + 9 * 2 + 2)


def test_loop_census_counts_each_loop_body_apart_nested_ones_below_their_parent():
    """Hand-made HLO: an entry with one fusion and an outer loop (4 trips) whose body has a dot, an unfused
    copy, a two-branch conditional (one fusion each: both count) and an inner loop (trip count unknown)
    whose body has two fusions and a transpose; a fused computation's own copy is not a launch."""
    from experiments import bench

    hlo = """%fused_computation (p: f32[2]) -> f32[2] {
  %p = f32[2]{0} parameter(0)
  ROOT %copy.9 = f32[2]{0} copy(%p)
}

%branch_0 (p: f32[2]) -> f32[2] {
  ROOT %f.10 = f32[2]{0} fusion(%p), kind=kLoop, calls=%fused_computation
}

%branch_1 (p: f32[2]) -> f32[2] {
  ROOT %f.11 = f32[2]{0} fusion(%p), kind=kLoop, calls=%fused_computation
}

%inner (t: (s32[], f32[2])) -> (s32[], f32[2]) {
  %f.1 = f32[2]{0} fusion(%x), kind=kLoop, calls=%fused_computation
  %f.2 = f32[2]{0} fusion(%f.1), kind=kLoop, calls=%fused_computation
  ROOT %transpose.3 = f32[2]{0} transpose(%f.2), dimensions={0}
}

%outer (t: (s32[], f32[2])) -> (s32[], f32[2]) {
  %dot.4 = f32[2,2]{1,0} dot(%a, %b), lhs_contracting_dims={1}, rhs_contracting_dims={0}
  %copy.5 = f32[2]{0} copy(%y)
  %conditional.12 = f32[2]{0} conditional(%i, %y, %y), branch_computations={%branch_0, %branch_1}
  ROOT %while.6 = (s32[], f32[2]{0}, /*index=2*/f32[2]{0}) while(%t), condition=%c, body=%inner
}

ENTRY %main.1 (p: f32[2]) -> f32[2] {
  %fusion.7 = f32[2]{0} fusion(%p), kind=kLoop, calls=%fused_computation
  ROOT %while.8 = (s32[], f32[2]{0}) while(%t), condition=%c, body=%outer, backend_config={"known_trip_count":{"n":"4"}}
}"""  # noqa: E501
    rows = {r["loop"]: r for r in bench.loop_census(hlo)}
    assert list(rows) == ["-", "1", "1.1"]
    zeros = dict.fromkeys(bench.LOOP_OPS, 0)
    assert rows["-"] == {**zeros, "loop": "-", "trips": None, "fusion": 1}
    assert rows["1"] == {**zeros, "loop": "1", "trips": 4, "dot": 1, "copy": 1, "fusion": 2}
    assert rows["1.1"] == {**zeros, "loop": "1.1", "trips": None, "fusion": 2, "transpose": 1}


def test_loop_census_of_a_compiled_scan_in_a_scan_finds_both_loops_and_their_trips():
    import jax
    import jax.numpy as jnp

    from experiments import bench

    def f(x):
        def inner(c, _):
            return jnp.tanh(c @ c), None

        def outer(c, _):
            return jax.lax.scan(inner, c, None, length=3)[0] * 2.0, None

        return jax.lax.scan(outer, x, None, length=5)[0]

    rows = bench.loop_census(jax.jit(f).lower(jnp.ones((4, 4))).compile().as_text())
    assert [(r["loop"], r["trips"]) for r in rows] == [("-", None), ("1", 5), ("1.1", 3)]
    assert rows[2]["dot"] + rows[2]["fusion"] >= 1  # the matmul and tanh launch inside the inner body


def test_critical_path_is_the_longest_chain_of_dependent_launches():
    """Hand-made HLO: two independent chains from the parameter (fusion -> dot -> fusion, 3 launches; one
    transpose, 1), a conditional whose deeper branch has two fusions in a row (+2), a while of 2 known trips
    whose condition has one fusion and whose body has three in a row (+4 per trip), a bitcast and a tuple
    that add nothing: 3 + 2 + 2 * 4 = 13; without the trip count the loop counts once: 9."""
    from experiments import bench

    hlo = """%fused (p: f32[2]) -> f32[2] {
  %p = f32[2]{0} parameter(0)
  ROOT %copy.9 = f32[2]{0} copy(%p)
}

%deep (p: f32[2]) -> f32[2] {
  %p = f32[2]{0} parameter(0)
  %f.20 = f32[2]{0} fusion(%p), kind=kLoop, calls=%fused
  ROOT %f.21 = f32[2]{0} fusion(%f.20), kind=kLoop, calls=%fused
}

%shallow (p: f32[2]) -> f32[2] {
  %p = f32[2]{0} parameter(0)
  ROOT %f.22 = f32[2]{0} fusion(%p), kind=kLoop, calls=%fused
}

%cond (t: (s32[], f32[2])) -> pred[] {
  %t = (s32[], f32[2]{0}) parameter(0)
  ROOT %f.30 = pred[] fusion(%t), kind=kLoop, calls=%fused
}

%body (t: (s32[], f32[2])) -> (s32[], f32[2]) {
  %t = (s32[], f32[2]{0}) parameter(0)
  %f.31 = f32[2]{0} fusion(%t), kind=kLoop, calls=%fused
  %f.32 = f32[2]{0} fusion(%f.31), kind=kLoop, calls=%fused
  %f.33 = f32[2]{0} fusion(%f.32), kind=kLoop, calls=%fused
  ROOT %tuple.34 = (s32[], f32[2]{0}) tuple(%i, %f.33)
}

ENTRY %main.1 (p: f32[2]) -> (s32[], f32[2]) {
  %p = f32[2]{0} parameter(0)
  %fusion.1 = f32[2]{0} fusion(%p), kind=kLoop, calls=%fused
  %dot.2 = f32[2,2]{1,0} dot(%fusion.1, %fusion.1), lhs_contracting_dims={1}, rhs_contracting_dims={0}
  %fusion.3 = f32[2]{0} fusion(%dot.2), kind=kLoop, calls=%fused
  %transpose.4 = f32[2]{0} transpose(%p), dimensions={0}
  %bitcast.5 = f32[2]{0} bitcast(%fusion.3)
  %conditional.6 = f32[2]{0} conditional(%i, %bitcast.5, %transpose.4), branch_computations={%shallow, %deep}
  %tuple.7 = (s32[], f32[2]{0}) tuple(%i, %conditional.6)
  ROOT %while.8 = (s32[], f32[2]{0}) while(%tuple.7), condition=%cond, body=%body, backend_config={"known_trip_count":{"n":"2"}}
}"""  # noqa: E501
    assert bench.critical_path(hlo) == 13
    assert bench.critical_path(hlo.replace(', backend_config={"known_trip_count":{"n":"2"}}', "")) == 9


def test_critical_path_of_a_compiled_program_follows_its_dependencies():
    """Eight matmuls: as one chain the path holds all of them; as eight independent products of the input,
    summed at the end, it is about two launches long."""
    import jax
    import jax.numpy as jnp

    from experiments import bench

    def chain(x):
        for _ in range(8):
            x = jnp.tanh(x @ x)
        return x

    def fan(x):
        return sum(jnp.tanh(x @ (x + i)) for i in range(8))

    x = jnp.ones((16, 16))
    deep = bench.critical_path(jax.jit(chain).lower(x).compile().as_text())
    wide = bench.critical_path(jax.jit(fan).lower(x).compile().as_text())
    assert deep >= 8 and wide <= 4, (deep, wide)


def test_dot_flops_counts_matmuls_worked_out_by_hand_by_network_and_pass():
    """x [8,3] -> Dense(4) -> tanh -> Dense(5), its grad w.r.t. the parameters, inside a scan of 3:
    forward 2*8*3*4 + 2*8*4*5 = 512 FLOPs, backward (dW2 = h^T g, dh = g W2^T, dW1 = x^T dh; no dx)
    320 + 320 + 192 = 832, each x 3 trips; a while loop's body counts once, its rows marked."""
    import flax.linen as nn
    import jax
    import jax.numpy as jnp

    from experiments.bench import dot_flops, network_of

    class Net(nn.Module):
        @nn.compact
        def __call__(self, x):
            return nn.Dense(5)(jnp.tanh(nn.Dense(4)(x)))

    net, x = Net(), jnp.ones((8, 3))
    params = net.init(jax.random.key(0), x)
    grad = jax.grad(lambda p: jnp.sum(net.apply(p, x)))

    def body(carry, _):
        return carry, grad(params)

    def scanned(p):
        return jax.lax.scan(body, 0.0, None, length=3)[1]

    flops = dot_flops(jax.make_jaxpr(scanned)(params), package="tests/experiments", entry="scanned")
    by_pass = {}
    for (_, network, pass_), n in flops.items():
        assert network == "Net"
        by_pass[pass_] = by_pass.get(pass_, 0) + n
    assert by_pass == {"forward": 3 * 512, "backward": 3 * 832}

    looped = jax.make_jaxpr(
        lambda p: jax.lax.while_loop(lambda c: c[0] < 2, lambda c: (c[0] + 1, grad(p)), (0, p))
    )
    flops = dot_flops(looped(params), package="tests/experiments")
    assert sum(flops.values()) == 512 + 832 and all(s.endswith(" (per loop trip)") for s, _, _ in flops)
    assert network_of("transpose(jvp(vmap(ConsistencyNet)))/MLP_0/Dense_1") == ("ConsistencyNet", "backward")
    assert network_of("vmap(MLP)/Dense_0") == ("MLP", "forward") and network_of("") == ("-", "forward")


def test_caller_of_names_the_learner_step_that_update_called():
    from types import SimpleNamespace

    from experiments.bench import caller_of

    def traceback(*frames):  # innermost first, as JAX records them
        return SimpleNamespace(frames=[SimpleNamespace(function_name=f, file_name=p) for p, f in frames])

    pkg, other = "/r/cpig_jax/algos/cpig/learner.py", "/r/site-packages/jax/core.py"
    full = traceback((pkg, "mlp"), (other, "bind"), (pkg, "update_actors"), (pkg, "update"), (other, "main"))
    assert caller_of(full, "cpig_jax/algos", "update") == "update_actors"
    cut = traceback((pkg, "mlp"), (other, "bind"), (pkg, "Nets.agent_step"))  # stops short of `update`
    assert caller_of(cut, "cpig_jax/algos", "update") == "Nets.agent_step"
    assert caller_of(traceback((pkg, "update")), "cpig_jax/algos", "update") == "update"
    assert caller_of(traceback((other, "bind")), "cpig_jax/algos", "update") == "-"


def test_traffic_counts_each_launchs_bytes_by_kind_worked_out_by_hand():
    """Hand-made compiled HLO: a matmul fusion (f32[4,8] x f32[8,8] -> f32[4,8]: 128 + 256 + 128 bytes), an
    elementwise loop fusion that writes one 10-element parameter leaf from a 1,000-element flat update
    vector (reads 10 elements of it, not 1,000: 40 + 40 + 40 bytes), a reduction fusion over a gradient
    (reads its whole 256-element operand: 1,024 + 4 bytes) and a draw; the fused bodies are not launches."""
    from experiments import bench

    hlo = """%fused_dot (a: f32[4,8], b: f32[8,8]) -> f32[4,8] {
  %a = f32[4,8]{1,0} parameter(0)
  %b = f32[8,8]{1,0} parameter(1)
  ROOT %d = f32[4,8]{1,0} dot(%a, %b), lhs_contracting_dims={1}, rhs_contracting_dims={0}
}

%fused_leaf (p: f32[10], u: f32[1000]) -> f32[10] {
  %p = f32[10]{0} parameter(0)
  %u = f32[1000]{0} parameter(1)
  %s = f32[10]{0} slice(%u), slice={[990:1000]}
  ROOT %add.1 = f32[10]{0} add(%p, %s)
}

%fused_norm (g: f32[16,16]) -> f32[] {
  %g = f32[16,16]{1,0} parameter(0)
  %c = f32[] constant(0)
  ROOT %r = f32[] reduce(%g, %c), dimensions={0,1}, to_apply=%sum
}

ENTRY %main (x: f32[4,8]) -> f32[4,8] {
  %x = f32[4,8]{1,0} parameter(0)
  %w = f32[8,8]{1,0} parameter(1)
  %leaf = f32[10]{0} parameter(2)
  %flat = f32[1000]{0} parameter(3)
  %grad = f32[16,16]{1,0} parameter(4)
  %k = u32[2]{0} parameter(5)
  %new = f32[10]{0} fusion(%leaf, %flat), kind=kLoop, calls=%fused_leaf, metadata={op_name="jit(u)/add"}
  %norm = f32[] fusion(%grad), kind=kInput, calls=%fused_norm, metadata={op_name="transpose(jvp(MLP))/r"}
  %bits = u32[2]{0} fusion(%k), kind=kLoop, calls=%fused_leaf, metadata={op_name="jit(_normal)/t"}
  ROOT %y = f32[4,8]{1,0} fusion(%x, %w), kind=kOutput, calls=%fused_dot, metadata={op_name="jvp(MLP)/d"}
}"""
    moved = bench.traffic(hlo)
    kinds = dict(
        zip(
            ("matmul", "forward", "backward", "outside", "random", "unnamed"),
            bench.TRAFFIC_KINDS,
            strict=True,
        )
    )
    assert moved[kinds["matmul"]] == (128 + 256 + 128, 1)
    assert moved[kinds["outside"]] == (40 + 40 + 40, 1)
    assert moved[kinds["backward"]] == (1024 + 4, 1)
    assert moved[kinds["random"]] == (8 + 8, 1)
    assert moved[kinds["forward"]] == moved[kinds["unnamed"]] == (0, 0)
    table = bench.traffic_table(hlo, "hand-made")
    assert "| matmuls | 0.0 | 30.5% | 1 |" in table  # 512 of 1,676 bytes


def test_traffic_counts_an_operand_a_fusion_only_slices_at_the_slices_size():
    """A reduction fusion (not an elementwise loop) reading two 16-element slices of a 1,000-element flat
    vector reads 2 x 64 bytes of it, not 4,000."""
    from experiments import bench

    hlo = """%fused_two (v: f32[1000]) -> f32[] {
  %v = f32[1000]{0} parameter(0)
  %a = f32[16]{0} slice(%v), slice={[0:16]}
  %b = f32[16]{0} slice(%v), slice={[16:32]}
  %m = f32[16]{0} multiply(%a, %b)
  %c = f32[] constant(0)
  ROOT %r = f32[] reduce(%m, %c), dimensions={0}, to_apply=%sum
}

ENTRY %main (v: f32[1000]) -> f32[] {
  %v = f32[1000]{0} parameter(0)
  ROOT %dot_of_slices = f32[] fusion(%v), kind=kInput, calls=%fused_two, metadata={op_name="jit(u)/r"}
}"""
    assert bench.traffic(hlo)[bench.TRAFFIC_KINDS[3]] == (2 * 64 + 4, 1)

"""The printed summary of ``tabjax bench`` (:mod:`tabjax.bench._run`): its rates, ratios and costs;
and the profile's Markdown (``--profile``)."""
from __future__ import annotations


def table(result: dict) -> str:
    """The printed summary: rollout-steps/s of tabjax and each baseline, and tabjax's ratio to
    each (NumPy: its faster dtype, marked 32 or 64; diffrax: equivalent rollout-steps/s)."""
    rate = lambda v: f"{v:.3g}" if v else "-"
    ratio = lambda v: f"{v:.1f}" if v else "-"
    head = ("controller", "dtype", "batch", "tabjax", "numpy32", "numpy64", "vmap_scan", "diffrax",
            "x_numpy", "x_vmap", "x_diffrax")
    widths = (10, 8, 7, 10, 10, 10, 10, 10, 8, 7, 9)
    row = lambda cells: " ".join(f"{c:{w}s}" if i < 2 else f"{c:>{w}s}" for i, (c, w) in enumerate(zip(cells, widths)))
    lines = [row(head)]
    for r in result["ratios"]:
        faster = (r["numpy_faster_dtype"] or "")[-2:]
        lines.append(row((r["controller"], r["dtype"], str(r["batch"]), rate(r["tabjax_rollout_steps_per_s"]),
                          rate(r["numpy_float32_rollout_steps_per_s"]), rate(r["numpy_float64_rollout_steps_per_s"]),
                          rate(r["vmap_scan_rollout_steps_per_s"]), rate(r["diffrax_rollout_steps_per_s"]),
                          f"{ratio(r['ratio'])}/{faster}" if r["ratio"] else "-", ratio(r["ratio_vmap_scan"]),
                          ratio(r["ratio_diffrax"]))))
    diffrax = result["baselines"]["diffrax"]
    if "skipped" in diffrax:
        lines.append(f"diffrax baseline skipped: {diffrax['skipped']}")
    else:
        steps = [r for r in result["records"] if r["engine"] == "diffrax"]
        lines.append(f"diffrax: {diffrax['solver']}, rtol {diffrax['rtol']:g}, atol {diffrax['atol']:g}, {diffrax['dtype']}; "
                     "accepted steps (mean over rows) " + ", ".join(
                         f"{r['controller']} {r['batch']} rows {r['accepted_steps_mean']:.0f} vs tabjax {r['steps']}"
                         + ("" if r["successful"] else " (FAILED)") for r in steps))
    g = result["gradient"]
    lines.append(f"gradient of the tuning objective: {g['ratio']:.2f} x the forward time in {g['gradient_mode']} mode "
                 f"({g['value_and_grad_s']:.2f} s vs {g['forward_s']:.2f} s; {g['train_count']} rollouts x {g['steps']} steps), "
                 f"{g['ratio_reverse']:.2f} x in reverse mode")
    lines.append("input channel (afsmc, smpi; throughput relative to every stage off): " + ", ".join(
        f"{r['controller']} {r['channel']} {r['relative_to_off']:.2f}" for r in result["channel"] if r["channel"] != "off"))
    lines.append("sweep compile times: " + ", ".join(f"{k} {v['compile_s']:.1f} s" for k, v in result["sweep_compile"].items()))
    for key, a in result["arithmetic"].items():
        frac = f"{a['fraction_of_peak']:.2%}" if a["fraction_of_peak"] else "n/a"
        xla = f", {a['fraction_of_xla_vector_peak']:.2%} of its peak in XLA's 256-bit vectors" if a.get("fraction_of_xla_vector_peak") else ""
        lines.append(f"{key}: {a['flops_per_rollout_step']:.0f} flops/rollout-step, {a['achieved_gflops']:.2f} GFLOP/s "
                     f"= {frac} of the machine's peak{xla}")
    return "\n".join(lines)


def profile_markdown(result: dict, top: int = 12) -> str:
    """``tabjax bench --profile``'s profile.md (:mod:`tabjax.bench._profile`): the breakdown as a
    person reads it."""
    t = result["trace"]
    lines = [f"# Where a step goes: {result['controller']}, {result['dtype']}, {result['batch']} rollouts x "
             f"{result['steps']} steps on {result['devices']} device(s)", "",
             f"- {result['rollout_steps_per_s']:.3g} rollout-steps/s; per rollout-step XLA's cost analysis counts "
             f"{result['per_rollout_step']['flops']:.0f} flops and {result['per_rollout_step']['bytes']:.0f} bytes "
             f"read and written by kernels ({result['flops_per_byte']:.2f} flops per byte): "
             f"{result['achieved_gflops']:.1f} GFLOP/s and {result['achieved_kernel_gb_s']:.0f} GB/s of kernel traffic."]
    if "unavailable" in t:
        return "\n".join(lines + [f"- trace: {t['unavailable']}", ""])
    lines += [f"- Per step and device ({result['rows_per_device']} rows): {t['kernels_per_step']:.0f} kernels, "
              f"{t['us_per_step']:.0f} us, {t['in_kernels_share']:.0%} of it inside kernels "
              f"({t['us_per_kernel']:.2f} us per kernel, the rest between them).", "",
              "| kernel kind | share of kernel time | per step | us per step | JAX operation (most common) |",
              "|---|---|---|---|---|"]
    for row in t["by_kind"][:top]:
        lines.append(f"| `{row['kind']}` | {row['share']:.1%} | {row['per_step']:.0f} | {row['us_per_step']:.1f} | "
                     f"`{row['operation'] or '-'}` |")
    rest = t["by_kind"][top:]
    if rest:
        lines.append(f"| {len(rest)} other kinds | {sum(r['share'] for r in rest):.1%} | "
                     f"{sum(r['per_step'] for r in rest):.0f} | {sum(r['us_per_step'] for r in rest):.1f} | |")
    return "\n".join(lines + [""])

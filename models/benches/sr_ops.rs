//! Where tract spends its time on one tile of an OmDF-SR network: the optimised plan is run
//! several times with a timer around every node, and the time is summed per operator kind
//! (median tile over the runs), largest first.
//!
//! `cargo bench -p models --bench sr_ops -- MODEL.onnx [RUNS] [NODES]` (NODES: how many of the
//! slowest nodes to list, 12 by default)

use std::collections::BTreeMap;
use std::time::Instant;
use tract_onnx::prelude::*;

fn main() -> TractResult<()> {
    let args: Vec<String> = std::env::args().skip(1).filter(|a| !a.starts_with("--")).collect();
    let Some(file) = args.first() else {
        eprintln!("usage: cargo bench -p models --bench sr_ops -- MODEL.onnx [RUNS] [NODES]");
        std::process::exit(2);
    };
    let runs: usize = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(5);
    let listed: usize = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(12);
    let model = tract_onnx::onnx().model_for_path(file)?.into_typed()?;
    let facts: Vec<Vec<usize>> = (0..model.inputs.len())
        .map(|i| {
            let f = model.input_fact(i)?;
            f.shape
                .as_concrete()
                .map(<[usize]>::to_vec)
                .ok_or_else(|| TractError::msg(format!("input {i} has no fixed shape")))
        })
        .collect::<TractResult<_>>()?;
    let plan = model.into_optimized()?.into_runnable()?;
    let mut state = plan.spawn()?;
    let inputs = || -> TractResult<TVec<TValue>> {
        facts
            .iter()
            .map(|s| {
                let n: usize = s.iter().product();
                let v: Vec<f32> = (0..n).map(|i| ((i * 2654435761) % 1000) as f32 / 1000.0).collect();
                Ok(Tensor::from_shape(s, &v)?.into_tvalue())
            })
            .collect()
    };
    state.run(inputs()?)?;
    let mut per_run: Vec<BTreeMap<String, (f64, usize)>> = Vec::new();
    let mut per_node: Vec<BTreeMap<usize, f64>> = Vec::new();
    let mut totals = Vec::new();
    for _ in 0..runs {
        let mut by_op: BTreeMap<String, (f64, usize)> = BTreeMap::new();
        let mut by_node: BTreeMap<usize, f64> = BTreeMap::new();
        // The inputs are made before the clock starts: the total is the plan's run alone.
        let run_inputs = inputs()?;
        let t0 = Instant::now();
        state.run_plan_with_eval(run_inputs, |ctx, op_state, node, input| {
            let t = Instant::now();
            let r = tract_onnx::tract_core::plan::eval(ctx, op_state, node, input);
            let e = by_op.entry(node.op().name().to_string()).or_default();
            e.0 += t.elapsed().as_secs_f64() * 1e3;
            e.1 += 1;
            *by_node.entry(node.id).or_default() += t.elapsed().as_secs_f64() * 1e3;
            r
        })?;
        totals.push(t0.elapsed().as_secs_f64() * 1e3);
        per_run.push(by_op);
        per_node.push(by_node);
    }
    let mut order: Vec<usize> = (0..runs).collect();
    order.sort_by(|&a, &b| totals[a].total_cmp(&totals[b]));
    let med = order[runs / 2];
    let total = totals[med];
    let mut rows: Vec<(&String, &(f64, usize))> = per_run[med].iter().collect();
    rows.sort_by(|a, b| b.1.0.total_cmp(&a.1.0));
    println!(
        "tract {file}: one tile {:?} in {total:.2} ms (median of {runs}), {} nodes in the optimised plan",
        facts,
        plan.model().nodes().len()
    );
    for (op, (ms, n)) in rows {
        println!("  {op:<28} {ms:>8.2} ms {:>5.1} %  ({n} nodes)", 100.0 * ms / total);
    }
    let mut nodes: Vec<(&usize, &f64)> = per_node[med].iter().collect();
    nodes.sort_by(|a, b| b.1.total_cmp(a.1));
    println!("  slowest nodes:");
    for &(&id, ms) in nodes.iter().take(listed) {
        let node = plan.model().node(id);
        let facts = plan.model().node_input_facts(id)?;
        let shapes: Vec<String> = facts.iter().map(|f| format!("{:?}", f.shape)).collect();
        println!("  {ms:>8.2} ms  {} {}  in {}", node.op().name(), node.name, shapes.join(" "));
    }
    Ok(())
}

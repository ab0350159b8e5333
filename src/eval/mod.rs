//! Evaluation, reports and charts. For now: charts of measured data (benchmarks).

pub mod chart;

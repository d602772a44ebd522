"""Design analyses of redundancy: force capability (:mod:`par4.analysis.capability`),
cycle time (:mod:`par4.analysis.cycle`) and n-armed robots (:mod:`par4.analysis.arms`)."""

"""bayesgrasp.data: seeded, sharded, resumable grasp datasets.

- :mod:`~bayesgrasp.data.storage`: crash-safe HDF5 shards and the manifest;
- :mod:`~bayesgrasp.data.proposals`: grasp proposals with exact densities;
- :mod:`~bayesgrasp.data.generation`: scene -> observation -> labelled grasps, per shard;
- :mod:`~bayesgrasp.data.parallel`: resumable, growable runs, local processes or Ray;
- :mod:`~bayesgrasp.data.lock`: one writing run per dataset folder;
- :mod:`~bayesgrasp.data.relabel`: a dataset's labels under the benchmark's execution (contact allowed);
- :mod:`~bayesgrasp.data.dataset`: PyTorch datasets and a balanced sampler.

Simulation modules are imported lazily (inside the functions that need them).
"""

from bayesgrasp.data.dataset import BalancedBatchSampler, GraspDataset, GraspView
from bayesgrasp.data.generation import (
    SHIPPED_CONFIGS,
    ShardResult,
    derive_seed,
    generate_scene_data,
    generate_shard,
    load_config,
    occupancy_labels,
    reason_names,
    shard_name,
    write_generated_shard,
)
from bayesgrasp.data.lock import FolderLock, FolderLockedError
from bayesgrasp.data.parallel import BACKENDS, GenerationSummary, plan_missing, plan_shards, run_generation
from bayesgrasp.data.proposals import (
    GraspBatch,
    MixtureProposal,
    PosteriorProposal,
    PriorProposal,
    Proposal,
    ProposalContext,
    SurfaceNormalProposal,
    TopDownProposal,
    build_proposal,
    uniform_prior,
)
from bayesgrasp.data.relabel import RelabelSummary, relabel_dataset
from bayesgrasp.data.storage import (
    CorruptShardError,
    Manifest,
    ShardRecord,
    check_disjoint_shards,
    read_shard,
    verify_shard,
    write_shard,
)

__all__ = [
    "BACKENDS", "SHIPPED_CONFIGS", "BalancedBatchSampler", "CorruptShardError", "FolderLock",
    "FolderLockedError", "GenerationSummary",
    "GraspBatch", "GraspDataset", "GraspView", "Manifest", "MixtureProposal", "PosteriorProposal",
    "PriorProposal", "Proposal", "ProposalContext", "RelabelSummary", "ShardRecord", "ShardResult", "SurfaceNormalProposal",
    "TopDownProposal", "build_proposal", "derive_seed", "generate_scene_data", "generate_shard",
    "load_config", "occupancy_labels", "plan_missing", "plan_shards", "read_shard", "reason_names", "relabel_dataset",
    "run_generation",
    "shard_name", "uniform_prior", "verify_shard", "check_disjoint_shards", "write_generated_shard", "write_shard",
]

"""The fields of the custom resources that deploy/ uses, as their projects document them.

Kubernetes' schemas (kubernetes-validate) do not cover custom resources, so this module
describes each one we emit, level by level, transcribed by hand from the project's API types
(the Go structs behind its CRD) at the release named in SOURCES. `check_resource` rejects an
unknown field, a wrong type, a missing required field or a value outside an enum, naming the
path. Embedded Kubernetes types (a Job template, an EnvVar list, ResourceRequirements, object
metadata) are handed back to be validated against the real Kubernetes schemas. A field that
the project documents but this file does not model (`Unmodelled`) is an error when used:
extend the model from the source first.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from typing import Any

SOURCES = {
    "trainer.kubeflow.org/v1alpha1": (
        "kubeflow/trainer v2.3.0: pkg/apis/trainer/v1alpha1/trainjob_types.go and "
        "trainingruntime_types.go (CRDs: manifests/base/crds/trainer.kubeflow.org_*.yaml); "
        "torch env injection: docs/operator-guides/ml-policy.md; reserved PET_* names: "
        "pkg/constants/constants.go TorchRunReservedEnvNames"
    ),
    "jobset.x-k8s.io/v1alpha2": (
        "kubernetes-sigs/jobset v0.12.0 (the version kubeflow/trainer v2.3.0 embeds, go.mod): "
        "api/jobset/v1alpha2/jobset_types.go; pod labels: the constants at its top"
    ),
    "scheduling.volcano.sh/v1beta1": (
        "volcano-sh/apis v1.15.0: pkg/apis/scheduling/v1beta1/types.go (PodGroupSpec, "
        "QueueSpec; Queue is cluster-scoped); pod annotation: labels.go KubeGroupNameAnnotationKey"
    ),
    "kueue.x-k8s.io": (
        "kubernetes-sigs/kueue v0.19.2: site/data/labels_and_annotations.yaml (the reference "
        "page 'Labels and Annotations'); site/content/en/docs/tasks/run/jobs.md"
    ),
}

STR, INT, BOOL = "string", "integer", "boolean"


@dataclass
class Obj:
    fields: dict[str, Any]
    required: tuple[str, ...] = ()


@dataclass
class List:
    item: Any
    max_items: int | None = None


@dataclass
class Map:
    value: Any


@dataclass
class Enum:
    values: tuple[str, ...]


@dataclass
class Core:
    """An embedded Kubernetes type, validated against the Kubernetes schemas."""

    kind: str  # ObjectMeta, JobTemplateSpec, EnvVars, ResourceRequirements, ResourceList, LabelSelector


@dataclass
class Unmodelled:
    what: str


@dataclass
class Str:
    min_length: int = 0
    max_length: int | None = None
    pattern: str | None = None


@dataclass
class Int:
    minimum: int | None = None


# --- kubeflow/trainer v2.3.0 -------------------------------------------------------------

RUNTIME_REF = Obj(
    {
        "name": Str(1, 253),
        "apiGroup": Str(0, 253),
        "kind": Str(0, 253),  # TrainingRuntime or ClusterTrainingRuntime (default)
    },
    required=("name",),
)

TRAINER = Obj(
    {
        "image": Str(0, 500),
        "command": List(STR, 128),
        "args": List(STR, 128),
        "env": Core("EnvVars"),
        "numNodes": Int(1),
        "numProcPerNode": Int(1),
        "resourcesPerNode": Core("ResourceRequirements"),
    }
)

TRAINJOB_SPEC = Obj(
    {
        "runtimeRef": RUNTIME_REF,
        "initializer": Unmodelled("TrainJob initializer (dataset/model initializers)"),
        "trainer": TRAINER,
        "runtimePatches": Unmodelled("TrainJob runtimePatches"),
        "suspend": BOOL,
        "activeDeadlineSeconds": Int(1),
        "managedBy": Enum(("trainer.kubeflow.org/trainjob-controller", "kueue.x-k8s.io/multikueue")),
    },
    required=("runtimeRef",),
)

ENV_INJECTION = Obj(
    {
        "targets": List(
            Obj(
                {
                    "jobName": Str(1, 253),
                    # CRD rule: never the main `node` container (it always gets PET_*).
                    "containerNames": List(Str(1, 63, pattern=r"^(?!node$)"), 8),
                },
                required=("containerNames", "jobName"),
            )
        )
    }
)

ML_POLICY = Obj(
    {
        "numNodes": Int(1),
        # v2.3.0's torch policy has only envInjection (numProcPerNode is the TrainJob's).
        "torch": Obj({"envInjection": ENV_INJECTION}),
        "mpi": Unmodelled("mlPolicy.mpi"),
        "flux": Unmodelled("mlPolicy.flux"),
        "jax": Unmodelled("mlPolicy.jax"),
        "xgboost": Unmodelled("mlPolicy.xgboost"),
    }
)

# --- kubernetes-sigs/jobset v0.12.0 ------------------------------------------------------

REPLICATED_JOB = Obj(
    {
        "name": Str(1, 63),
        "groupName": Str(0, 63),
        "template": Core("JobTemplateSpec"),
        "replicas": Int(0),
        "dependsOn": List(Obj({"name": STR, "status": Enum(("Ready", "Complete"))}, ("name", "status"))),
    },
    required=("name", "template"),
)

JOBSET_SPEC = Obj(
    {
        "replicatedJobs": List(REPLICATED_JOB),
        "network": Obj({"enableDNSHostnames": BOOL, "subdomain": STR, "publishNotReadyAddresses": BOOL}),
        "successPolicy": Obj({"operator": Enum(("All", "Any")), "targetReplicatedJobs": List(STR)}, ("operator",)),
        "failurePolicy": Obj(
            {
                "maxRestarts": Int(0),
                "restartStrategy": Enum(("Recreate", "BlockingRecreate", "InPlaceRestart")),
                "rules": Unmodelled("failurePolicy.rules"),
            }
        ),
        "startupPolicy": Obj({"startupPolicyOrder": Enum(("AnyOrder", "InOrder"))}, ("startupPolicyOrder",)),
        "suspend": BOOL,
        "coordinator": Obj({"replicatedJob": STR, "jobIndex": Int(0), "podIndex": Int(0)}, ("replicatedJob",)),
        "managedBy": STR,
        "ttlSecondsAfterFinished": Int(0),
        "volumeClaimPolicies": Unmodelled("volumeClaimPolicies"),
    }
)

TRAINING_RUNTIME_SPEC = Obj(
    {
        "mlPolicy": ML_POLICY,
        "podGroupPolicy": Obj(
            {
                "coscheduling": Obj({"scheduleTimeoutSeconds": Int(0)}),
                "volcano": Obj({"networkTopology": Unmodelled("podGroupPolicy.volcano.networkTopology")}),
            }
        ),
        "template": Obj({"metadata": Core("ObjectMeta"), "spec": JOBSET_SPEC}),
    }
)

# --- volcano-sh/apis v1.15.0 --------------------------------------------------------------

PODGROUP_SPEC = Obj(
    {
        "minMember": Int(0),
        "minTaskMember": Map(INT),
        "queue": STR,
        "priorityClassName": STR,
        "minResources": Core("ResourceList"),
        "networkTopology": Unmodelled("PodGroup networkTopology"),
        "subGroupPolicy": Unmodelled("PodGroup subGroupPolicy"),
    }
)

QUEUE_SPEC = Obj(
    {
        "weight": Int(0),
        "capability": Core("ResourceList"),
        "reclaimable": BOOL,
        "extendClusters": Unmodelled("Queue extendClusters"),
        "guarantee": Obj({"resource": Core("ResourceList")}),
        "affinity": Unmodelled("Queue affinity"),
        "type": STR,
        "parent": STR,
        "deserved": Core("ResourceList"),
        "priority": INT,
        "dequeueStrategy": STR,
    }
)

# (apiVersion, kind) -> (spec model, namespaced)
RESOURCES = {
    ("trainer.kubeflow.org/v1alpha1", "TrainJob"): (TRAINJOB_SPEC, True),
    ("trainer.kubeflow.org/v1alpha1", "TrainingRuntime"): (TRAINING_RUNTIME_SPEC, True),
    ("trainer.kubeflow.org/v1alpha1", "ClusterTrainingRuntime"): (TRAINING_RUNTIME_SPEC, False),
    ("jobset.x-k8s.io/v1alpha2", "JobSet"): (JOBSET_SPEC, True),
    ("scheduling.volcano.sh/v1beta1", "PodGroup"): (PODGROUP_SPEC, True),
    ("scheduling.volcano.sh/v1beta1", "Queue"): (QUEUE_SPEC, False),
}

# Torch plugin: env names a TrainJob's trainer.env must not set.
TORCH_RESERVED_ENV = {"PET_NNODES", "PET_NPROC_PER_NODE", "PET_NODE_RANK", "PET_MASTER_ADDR", "PET_MASTER_PORT"}
TRAINER_ANCESTOR_LABEL = ("trainer.kubeflow.org/trainjob-ancestor-step", "trainer")
JOBSET_NAME_LABEL = "jobset.sigs.k8s.io/jobset-name"
VOLCANO_GROUP_ANNOTATION = "scheduling.k8s.io/group-name"

# Kueue's documented keys (type, what they are used on), v0.19.2. Only keys on Jobs may be
# put on the objects we emit.
KUEUE_KEYS = {
    ("kueue.x-k8s.io/queue-name", "Label"): "Kueue-managed Jobs",
    ("kueue.x-k8s.io/priority-class", "Label"): "Kueue-managed Jobs",
    ("kueue.x-k8s.io/max-exec-time-seconds", "Label"): "Kueue-managed Jobs",
    ("kueue.x-k8s.io/prebuilt-workload-name", "Label"): "Kueue-managed Jobs",
    ("kueue.x-k8s.io/admission-gated-by", "Annotation"): "Kueue-managed Jobs",
    ("kueue.x-k8s.io/job-min-parallelism", "Annotation"): "batch/Job",
    ("kueue.x-k8s.io/job-completions-equal-parallelism", "Annotation"): "batch/Job",
    ("kueue.x-k8s.io/elastic-job", "Annotation"): "Kueue-managed Jobs and Pods",
}
# Kinds Kueue manages as "Kueue-managed Jobs" that our files could carry the keys on.
KUEUE_JOB_KINDS = {"Job", "JobSet", "TrainJob", "StatefulSet", "Deployment"}

QUANTITY = re.compile(r"^[+-]?(\d+(\.\d*)?|\.\d+)([eE][+-]?\d+|Ki|Mi|Gi|Ti|Pi|Ei|n|u|m|k|M|G|T|P|E)?$")


@dataclass
class Findings:
    errors: list[str] = field(default_factory=list)
    # (path, kind, value): embedded Kubernetes types to validate with kubernetes-validate.
    core: list[tuple[str, str, Any]] = field(default_factory=list)


def _type_ok(kind: str, v: Any) -> bool:
    return {
        STR: isinstance(v, str),
        INT: isinstance(v, int) and not isinstance(v, bool),
        BOOL: isinstance(v, bool),
    }[kind]


def check(model: Any, value: Any, path: str, out: Findings) -> None:
    if isinstance(model, str):
        if not _type_ok(model, value):
            out.errors.append(f"{path}: expected {model}, got {value!r}")
    elif isinstance(model, Str):
        if not isinstance(value, str):
            out.errors.append(f"{path}: expected string, got {value!r}")
        elif len(value) < model.min_length or (model.max_length is not None and len(value) > model.max_length):
            out.errors.append(f"{path}: length {len(value)} outside [{model.min_length}, {model.max_length}]")
        elif model.pattern and not re.search(model.pattern, value):
            out.errors.append(f"{path}: {value!r} does not match {model.pattern}")
    elif isinstance(model, Int):
        if not _type_ok(INT, value):
            out.errors.append(f"{path}: expected integer, got {value!r}")
        elif model.minimum is not None and value < model.minimum:
            out.errors.append(f"{path}: {value} < minimum {model.minimum}")
    elif isinstance(model, Enum):
        if value not in model.values:
            out.errors.append(f"{path}: {value!r} not one of {list(model.values)}")
    elif isinstance(model, List):
        if not isinstance(value, list):
            out.errors.append(f"{path}: expected a list, got {value!r}")
            return
        if model.max_items is not None and len(value) > model.max_items:
            out.errors.append(f"{path}: {len(value)} items > maxItems {model.max_items}")
        for i, item in enumerate(value):
            check(model.item, item, f"{path}[{i}]", out)
    elif isinstance(model, Map):
        if not isinstance(value, dict):
            out.errors.append(f"{path}: expected a map, got {value!r}")
            return
        for k, v in value.items():
            check(model.value, v, f"{path}.{k}", out)
    elif isinstance(model, Obj):
        if not isinstance(value, dict):
            out.errors.append(f"{path}: expected an object, got {value!r}")
            return
        for k in model.required:
            if k not in value:
                out.errors.append(f"{path}: required field {k!r} missing")
        for k, v in value.items():
            if k not in model.fields:
                out.errors.append(f"{path}.{k}: unknown field (documented: {sorted(model.fields)})")
            else:
                check(model.fields[k], v, f"{path}.{k}", out)
    elif isinstance(model, Core):
        if model.kind == "ResourceList":
            if not isinstance(value, dict):
                out.errors.append(f"{path}: expected a resource list, got {value!r}")
            else:
                for k, q in value.items():
                    if not QUANTITY.match(str(q)):
                        out.errors.append(f"{path}.{k}: {q!r} is not a Kubernetes quantity")
        out.core.append((path, model.kind, value))
    elif isinstance(model, Unmodelled):
        out.errors.append(
            f"{path}: {model.what} is documented upstream but not modelled in tests/deploy/crd_fields.py; "
            "extend the model from its source first"
        )
    else:  # pragma: no cover - a bug in this file
        raise TypeError(f"bad model at {path}: {model!r}")


def check_resource(obj: dict, where: str) -> Findings:
    """Checks one custom resource against its documented fields."""
    out = Findings()
    key = (obj.get("apiVersion"), obj.get("kind"))
    if key not in RESOURCES:
        out.errors.append(f"{where}: {key[1]} {key[0]} is not a custom resource this test knows")
        return out
    model, namespaced = RESOURCES[key]
    for k in obj:
        if k not in ("apiVersion", "kind", "metadata", "spec"):
            out.errors.append(f"{where}.{k}: unknown top-level field")
    meta = obj.get("metadata") or {}
    if not meta.get("name"):
        out.errors.append(f"{where}: metadata.name missing")
    if not namespaced and "namespace" in meta:
        out.errors.append(f"{where}: {key[1]} is cluster-scoped; metadata.namespace must not be set")
    out.core.append((f"{where}.metadata", "ObjectMeta", meta))
    check(model, obj.get("spec", {}), f"{where}.spec", out)
    return out

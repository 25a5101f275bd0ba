apiVersion: v2
name: scipad
description: >-
  SCIPaD training on Kubernetes: the coordinator (StatefulSet + gRPC Service), the trainers as
  an Indexed Job with their decode workers, and the evaluation service that scores every new
  checkpoint in the object store.
type: application
version: 0.1.0
appVersion: "0.1.0"
kubeVersion: ">=1.27.0-0"
keywords: [depth-estimation, self-supervised, training, gpu]
maintainers:
  - name: scipad maintainers

{{- if eq .Values.scheduler.name "volcano" }}
# Gang scheduling: the coordinator and every trainer start together or not at all.
apiVersion: scheduling.volcano.sh/v1beta1
kind: PodGroup
metadata:
  name: {{ include "scipad.volcanoGroup" . }}
  labels:
    {{- include "scipad.labels" . | nindent 4 }}
spec:
  minMember: {{ add1 (int .Values.workers.count) }}
  queue: {{ .Values.scheduler.volcano.queue }}
  {{- with .Values.scheduler.volcano.priorityClassName }}
  priorityClassName: {{ . }}
  {{- end }}
  {{- if gt (int .Values.workers.gpus) 0 }}
  minResources:
    nvidia.com/gpu: {{ mul (int .Values.workers.count) (int .Values.workers.gpus) | quote }}
  {{- end }}
{{- if .Values.scheduler.volcano.createQueue }}
---
apiVersion: scheduling.volcano.sh/v1beta1
kind: Queue
metadata:
  name: {{ .Values.scheduler.volcano.queue }}
  labels:
    {{- include "scipad.labels" . | nindent 4 }}
spec:
  weight: {{ .Values.scheduler.volcano.queueWeight }}
  reclaimable: true
{{- end }}
{{- end }}

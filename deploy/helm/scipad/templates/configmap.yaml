apiVersion: v1
kind: ConfigMap
metadata:
  name: {{ include "scipad.fullname" . }}-config
  labels:
    {{- include "scipad.labels" . | nindent 4 }}
data:
  scipad.toml: |
    {{- .Values.run.config | trimSuffix "\n" | nindent 4 }}
  {{- if and .Values.decoders.sidecar (gt (int .Values.decoders.count) 0) }}
  decode.json: {{ required "decoders.decodeConfig (scipad-worker --print-decode-config) is required for decode sidecars" .Values.decoders.decodeConfig | quote }}
  {{- end }}
---
# S3 settings read by every scipad process (object_store's AWS_* variables); credentials are
# in the Secret.
apiVersion: v1
kind: ConfigMap
metadata:
  name: {{ include "scipad.fullname" . }}-env
  labels:
    {{- include "scipad.labels" . | nindent 4 }}
data:
  {{- with .Values.store.endpoint }}
  AWS_ENDPOINT_URL: {{ . | quote }}
  {{- end }}
  AWS_REGION: {{ .Values.store.region | quote }}
  AWS_ALLOW_HTTP: {{ .Values.store.allowHttp | toString | quote }}

{{- if not .Values.store.credentials.existingSecret }}
# S3 credentials. Empty keys are left out, so pods without them use the node's or the service
# account's credentials (instance profile, IRSA) as object_store finds them.
apiVersion: v1
kind: Secret
metadata:
  name: {{ include "scipad.secretName" . }}
  labels:
    {{- include "scipad.labels" . | nindent 4 }}
type: Opaque
{{- if or .Values.store.credentials.accessKeyId .Values.store.credentials.secretAccessKey }}
stringData:
  {{- with .Values.store.credentials.accessKeyId }}
  AWS_ACCESS_KEY_ID: {{ . | quote }}
  {{- end }}
  {{- with .Values.store.credentials.secretAccessKey }}
  AWS_SECRET_ACCESS_KEY: {{ . | quote }}
  {{- end }}
{{- end }}
{{- end }}

{{/* Names: <release>-scipad unless the release name already contains the chart's name. */}}
{{- define "scipad.fullname" -}}
{{- if contains .Chart.Name .Release.Name -}}
{{- .Release.Name | trunc 40 | trimSuffix "-" -}}
{{- else -}}
{{- printf "%s-%s" .Release.Name .Chart.Name | trunc 40 | trimSuffix "-" -}}
{{- end -}}
{{- end -}}

{{- define "scipad.labels" -}}
helm.sh/chart: {{ printf "%s-%s" .Chart.Name .Chart.Version }}
app.kubernetes.io/name: {{ .Chart.Name }}
app.kubernetes.io/instance: {{ .Release.Name }}
app.kubernetes.io/version: {{ .Chart.AppVersion | quote }}
app.kubernetes.io/managed-by: {{ .Release.Service }}
{{- end -}}

{{/* Selector labels of one component: include "scipad.selector" (list . "coordinator"). */}}
{{- define "scipad.selector" -}}
app.kubernetes.io/name: {{ (index . 0).Chart.Name }}
app.kubernetes.io/instance: {{ (index . 0).Release.Name }}
app.kubernetes.io/component: {{ index . 1 }}
{{- end -}}

{{- define "scipad.secretName" -}}
{{- default (printf "%s-s3" (include "scipad.fullname" .)) .Values.store.credentials.existingSecret -}}
{{- end -}}

{{- define "scipad.coordHost" -}}
{{- printf "%s-coord" (include "scipad.fullname" .) -}}
{{- end -}}

{{- define "scipad.volcanoGroup" -}}
{{- printf "%s-run" (include "scipad.fullname" .) -}}
{{- end -}}

{{/* Pod-level scheduler settings (Volcano: the scheduler and the PodGroup annotation). */}}
{{- define "scipad.schedulerName" -}}
{{- if eq .Values.scheduler.name "volcano" -}}
schedulerName: volcano
{{- end }}
{{- end -}}

{{- define "scipad.podAnnotations" -}}
{{- if eq .Values.scheduler.name "volcano" -}}
annotations:
  scheduling.k8s.io/group-name: {{ include "scipad.volcanoGroup" . }}
{{- end }}
{{- end -}}

{{/* Environment shared by every scipad container: S3 settings (ConfigMap), credentials (Secret). */}}
{{- define "scipad.envFrom" -}}
envFrom:
  - configMapRef:
      name: {{ include "scipad.fullname" . }}-env
  - secretRef:
      name: {{ include "scipad.secretName" . }}
{{- end -}}

{{- define "scipad.env" -}}
{{- with .Values.env }}
{{- toYaml . }}
{{- end }}
{{- end -}}

{{/* The dataset volume and its mount. */}}
{{- define "scipad.dataVolume" -}}
{{- if .Values.data.volume -}}
- name: data
  {{- toYaml .Values.data.volume | nindent 2 }}
{{- end }}
{{- end -}}

{{- define "scipad.dataMount" -}}
{{- if .Values.data.volume -}}
- name: data
  mountPath: {{ .Values.data.mountPath }}
  readOnly: true
{{- end }}
{{- end -}}

{{- /* The run's shared token (issue 11): a Secret mounted as a file, read-only for the pod;
every RPC between the coordinator and the trainers carries it. */ -}}
{{- define "scipad.authArg" -}}
- --auth-token-file=/etc/scipad-auth/token
{{- end }}
{{- define "scipad.authMount" -}}
- name: auth
  mountPath: /etc/scipad-auth
  readOnly: true
{{- end }}
{{- define "scipad.authVolume" -}}
- name: auth
  secret:
    secretName: {{ .Values.auth.tokenSecret }}
    defaultMode: 0400
    items:
      - key: token
        path: token
{{- end }}

{{- define "scipad.containerSecurity" -}}
securityContext:
  allowPrivilegeEscalation: false
  capabilities:
    drop: [ALL]
{{- end -}}

{{- define "scipad.image" -}}
{{- printf "%s:%s" (index . 0).Values.image.repository (index . 1) -}}
{{- end -}}

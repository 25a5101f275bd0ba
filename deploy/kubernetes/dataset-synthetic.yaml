# A dataset for a first run: the PVC `scipad-data` and a Job that renders scipad's synthetic
# KITTI-layout set into it (/data/synth, with splits/synth/{train,test}_files.txt).
#   kubectl apply -n NAMESPACE -f deploy/kubernetes/dataset-synthetic.yaml
#   kubectl wait -n NAMESPACE --for=condition=complete job/scipad-synth --timeout=30m
# Trainers on several nodes read it at the same time: use a ReadWriteMany storage class (NFS,
# CephFS, EFS, Filestore); on one GPU node ReadWriteOnce works too.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: scipad-data
spec:
  accessModes: [ReadWriteMany]
  resources:
    requests:
      storage: 20Gi
---
apiVersion: batch/v1
kind: Job
metadata:
  name: scipad-synth
spec:
  backoffLimit: 1
  template:
    spec:
      restartPolicy: Never
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        fsGroup: 10001
      containers:
        - name: synth
          image: scipad:cpu
          command: [scipad]
          args: [synth, --out, /data/synth, --preset, medium, --drives, "4", --frames, "200"]
          resources:
            requests: {cpu: "4", memory: 4Gi}
            limits: {memory: 4Gi}
          volumeMounts:
            - name: data
              mountPath: /data
      volumes:
        - name: data
          persistentVolumeClaim:
            claimName: scipad-data

# The evaluation service for the TrainJob of trainjob.yaml: scores every new checkpoint of the
# run once and writes results.json, report.html and report.md beside it in the store.
#   kubectl apply -n NAMESPACE -f deploy/kubeflow/eval.yaml
apiVersion: apps/v1
kind: Deployment
metadata:
  name: scipad-eval
  labels:
    app.kubernetes.io/name: scipad
    app.kubernetes.io/component: eval
spec:
  replicas: 1
  strategy:
    type: Recreate
  selector:
    matchLabels:
      app.kubernetes.io/name: scipad
      app.kubernetes.io/component: eval
  template:
    metadata:
      labels:
        app.kubernetes.io/name: scipad
        app.kubernetes.io/component: eval
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
      containers:
        - name: eval
          image: scipad:cpu
          command: [scipad-eval]
          args:
            - watch
            - --store=s3://scipad
            - --run=kitti-r18
            - --data=/data/kitti
            - --split=eigen
            - --kind=depth
            - --backend=flex
            - --poll-interval=60
            - --report
          envFrom:
            - configMapRef:
                name: scipad-env
            - secretRef:
                name: scipad-s3
          resources:
            requests: {cpu: "4", memory: 16Gi}
            limits: {memory: 16Gi}
          volumeMounts:
            - name: scratch
              mountPath: /tmp
            - name: data
              mountPath: /data
              readOnly: true
      volumes:
        - name: scratch
          emptyDir: {}
        - name: data
          persistentVolumeClaim:
            claimName: scipad-data
            readOnly: true
